"""rimeo-ml with any learnable observation family (issue 19): EM climbs the marginal
likelihood for every family, a user-defined family runs end to end and resumes exactly,
labelled steps are complete data (all steps labelled = supervised counting), calibrated
scores cannot mislead, and RIMEO says what it cannot learn."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.optimize
import scipy.stats
import torch
from conftest import make_random_mdp, random_theta

from rimeo_ppl import NoConfidenceWarning, NoisyTrajectory
from rimeo_ppl.data import observed_batch
from rimeo_ppl.errors import LearnerOptionError, LearnerStateError
from rimeo_ppl.learners import IncrementalLearner, RobustMLIRL, make_learner
from rimeo_ppl.models.families import (
    AsymmetricFeatureNoise,
    CalibratedConfidence,
    Eq6,
    LearnableObservation,
)
from rimeo_ppl.models.observation import pair_obs_features
from rimeo_ppl.models.program import prior_predictive

D = torch.float64
TRUTH = torch.tensor([0.85, 0.75, 0.9], dtype=D)


@pytest.fixture(scope="module")
def mdp():
    return make_random_mdp(4, 2, 2, horizon=None, discount=0.9, seed=9, M=3)


def _simulate(mdp, n, seed, length=3):
    """Observed and true trajectories; the scores are the Eq. 6 kernel with noise on the
    logit scale (so that no Beta fit is degenerate)."""
    pp = prior_predictive(mdp.with_horizon(length), n, [length] * n,
                          theta=random_theta(2, seed=1, scale=1.5), reliability=TRUTH,
                          seed=seed)
    gen = torch.Generator().manual_seed(seed)
    obs = [NoisyTrajectory(t.states, t.actions, torch.sigmoid(
        torch.logit(t.confidence) + 0.5 * torch.randn(len(t), generator=gen, dtype=D)))
        for t in pp.observed]
    return obs, pp.ground_truth


@pytest.fixture(scope="module")
def data(mdp):
    return _simulate(mdp, 16, 3)


class SharedFlip(LearnableObservation):
    """A user's family: one flip rate for every feature, the raw kernel."""

    def __init__(self, psi, eps):
        self.psi, self.eps = psi, torch.as_tensor(eps, dtype=D).reshape(1)

    def log_prob(self, mdp, observed, confidence=None):
        dis = (self.psi[observed].unsqueeze(-2) != self.psi).to(D).sum(-1)  # [..., P]
        return dis * self.eps.log() + (self.psi.shape[1] - dis) * torch.log1p(-self.eps)

    @property
    def generative(self):
        return False

    def parameter_vector(self):
        return self.eps

    def with_parameter_vector(self, vector):
        return SharedFlip(self.psi, vector)

    def statistics_size(self, mdp):
        return 2

    def statistics(self, mdp, pair_marginals, batch):
        E, po = pair_marginals @ self.psi, self.psi[batch.pairs]
        dis = (po * (pair_marginals.sum(-1, keepdim=True) - E) + (1 - po) * E).sum()
        return torch.stack([dis, batch.mask.sum() * self.psi.shape[1] - dis]).to(D)

    def m_step(self, mdp, statistics, prior=None, *, clip=1e-4):
        return SharedFlip(self.psi, (statistics[0] / statistics.sum()).clamp(clip, 1 - clip))

    def expected_log_likelihood(self, mdp, statistics, prior=None):
        return statistics[0] * self.eps.log().sum() + statistics[1] * torch.log1p(
            -self.eps).sum()


def _families(mdp):
    psi = pair_obs_features(mdp)
    return {
        "eq6-calibrated": dict(obs_model="eq6", confidence_model="calibrated"),
        "asymmetric": dict(obs_model="asymmetric"),
        "asymmetric-calibrated": dict(obs_model="asymmetric", confidence_model="calibrated"),
        "asymmetric-raw": dict(obs_model=AsymmetricFeatureNoise(psi, [0.9] * 3, [0.1] * 3,
                                                                normalized=False)),
        "user": dict(obs_model=SharedFlip(psi, 0.2)),
    }


@pytest.mark.parametrize("name", ["eq6-calibrated", "asymmetric", "asymmetric-calibrated",
                                  "asymmetric-raw", "user"])
def test_em_is_monotone_for_every_family(mdp, data, name):
    opts = _families(mdp)[name]
    learner = RobustMLIRL(mdp, em_iterations=6, prior_strength=0.0, l2=0.0, **opts)
    trace = learner.session(data[0]).diagnostics["em_log_likelihood"]
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(trace, trace[1:], strict=False)), trace
    assert trace[-1] > trace[0]
    # the reported session log-likelihood is the program's at the final parameters
    model = learner.current_model()
    assert isinstance(model, LearnableObservation)


def test_user_family_end_to_end_saves_and_resumes_exactly(mdp, data, tmp_path):
    psi = pair_obs_features(mdp)
    model = SharedFlip(psi, 0.2)
    learner = make_learner("rimeo-ml", mdp, obs_model=model, em_iterations=2)
    first = learner.session(data[0][:8])
    assert first.reliability is None and 0 < float(learner.current_model().eps) < 0.5
    learner.calibrate(data[0][8:10], data[1][8:10])
    path = tmp_path / "user.npz"
    learner.save(path)
    with pytest.raises(LearnerStateError):
        IncrementalLearner.load(path, mdp)  # the instance is not in the file
    with pytest.raises(LearnerStateError):
        IncrementalLearner.load(path, mdp, obs_model=SharedFlip(psi, 0.3))
    again = IncrementalLearner.load(path, mdp, obs_model=model)
    a, b = learner.session(data[0][10:]), again.session(data[0][10:])
    assert torch.equal(a.theta, b.theta)
    got, want = learner.state.to_arrays(), again.state.to_arrays()
    assert all(torch.equal(got[k], want[k]) for k in got)


@pytest.mark.parametrize("name", ["asymmetric", "asymmetric-calibrated", "eq6-kernel"])
def test_built_in_families_resume_exactly(mdp, data, tmp_path, name):
    opts = {} if name == "eq6-kernel" else _families(mdp)[name]
    learner = make_learner("rimeo-ml", mdp, **opts)
    learner.calibrate(data[0][:3], data[1][:3])  # before any session
    path = tmp_path / "before.npz"
    learner.save(path)
    loaded = IncrementalLearner.load(path, mdp)
    for chunk in (data[0][3:9], data[0][9:]):
        a, b = learner.session(chunk), loaded.session(chunk)
        assert torch.equal(a.theta, b.theta)
    learner.save(path)
    loaded = IncrementalLearner.load(path, mdp)
    got, want = learner.state.to_arrays(), loaded.state.to_arrays()
    assert all(torch.equal(got[k], want[k]) for k in got)


def test_options_are_checked(mdp):
    with pytest.raises(LearnerOptionError) as e:
        make_learner("rimeo-ml", mdp, obs_model="asymmetric", confidence_model="kernel")
    assert e.value.field == "confidence_model"
    with pytest.raises(LearnerOptionError) as e:
        make_learner("rimeo-ml", mdp, obs_model="asymmetric", obs_step="maxent")
    assert e.value.field == "obs_step"
    with pytest.raises(LearnerOptionError) as e:
        make_learner("rimeo-ml", mdp, obs_model=object())
    assert e.value.field == "obs_model"
    for method in ("rimeo", "rimeo-bayes"):
        with pytest.raises(LearnerOptionError) as e:
            make_learner(method, mdp, obs_model="asymmetric")
        assert e.value.field == "obs_model" and "rimeo-ml" in str(e.value)
        make_learner(method, mdp, obs_model="eq6")


def test_rimeo_without_scores_warns(mdp, data):
    blind = [NoisyTrajectory(t.states, t.actions, torch.full((len(t),), float("nan")))
             for t in data[0][:4]]
    learner = make_learner("rimeo", mdp)
    with pytest.warns(NoConfidenceWarning, match="rimeo-ml"):
        learner.session(blind)
    assert torch.equal(learner.reliability, torch.full((3,), 0.9, dtype=D))
    with warnings.catch_warnings():
        warnings.simplefilter("error", NoConfidenceWarning)
        make_learner("rimeo-ml", mdp, obs_model="asymmetric").session(blind)


# ---------------------------------------------------------------- labelled steps
def _pairs(mdp, data):
    o, g = observed_batch(mdp, data[0]), observed_batch(mdp, data[1])
    m = o.mask
    return o.pairs[m], g.pairs[m], o.confidence[m]


def test_all_steps_labelled_is_supervised_counting(mdp, data):
    psi = pair_obs_features(mdp)
    o, g, _ = _pairs(mdp, data)
    raw = AsymmetricFeatureNoise(psi, [0.9] * 3, [0.1] * 3, normalized=False)
    learner = make_learner("rimeo-ml", mdp, obs_model=raw, prior_strength=0.0)
    fitted = learner.calibrate(*data)
    po, pg = psi[o], psi[g]
    hit = (po * pg).sum(0) / pg.sum(0)
    false_alarm = (po * (1 - pg)).sum(0) / (1 - pg).sum(0)
    want = torch.cat([hit, false_alarm]).clamp(RobustMLIRL.CLIP, 1 - RobustMLIRL.CLIP)
    assert torch.allclose(fitted.parameter_vector(), want, rtol=0, atol=1e-12)
    assert torch.equal(learner.state.obs_parameters, fitted.parameter_vector())
    assert float(learner.state.labelled_steps) == o.numel()


@pytest.mark.parametrize("name", ["eq6", "asymmetric"])
def test_labelled_normalized_families_maximize_the_complete_data_likelihood(mdp, data, name):
    """``sum_t log P(o_t | g_t)`` from the dense matrix, maximized by scipy."""
    o, g, _ = _pairs(mdp, data)
    learner = make_learner("rimeo-ml", mdp, obs_model=name, prior_strength=0.0)
    fitted = learner.calibrate(*data)
    template = learner.family()
    K = template.parameter_vector().numel()

    def neg(x):
        x = torch.as_tensor(x, dtype=D)
        return -float(template.with_parameter_vector(x).log_matrix(mdp)[g, o].sum())

    clip = RobustMLIRL.CLIP
    res = scipy.optimize.minimize(neg, np.full(K, 0.5), method="L-BFGS-B",
                                  bounds=[(clip, 1 - clip)] * K,
                                  options={"ftol": 1e-15, "gtol": 1e-10})
    assert np.allclose(fitted.parameter_vector().numpy(), res.x, atol=1e-5)
    if name == "eq6":
        assert torch.equal(learner.reliability, fitted.parameter_vector())


def test_labelled_scores_calibrate_the_two_betas(mdp, data):
    o, g, c = _pairs(mdp, data)
    learner = make_learner("rimeo-ml", mdp, obs_model="asymmetric",
                           confidence_model="calibrated", prior_strength=0.0)
    fitted = learner.calibrate(*data)
    assert isinstance(fitted, CalibratedConfidence)
    x = c.clamp(1e-6, 1 - 1e-6).numpy()
    for side, sel in ((fitted.beta[:2], o == g), (fitted.beta[2:], o != g)):
        xs = x[sel.numpy()]

        def neg(z, xs=xs):
            return -scipy.stats.beta.logpdf(xs, *np.exp(z)).sum()

        res = scipy.optimize.minimize(neg, np.zeros(2), method="BFGS",
                                      options={"gtol": 1e-9})
        assert np.allclose(side.numpy(), np.exp(res.x), rtol=1e-4)


def test_uninformative_scores_do_not_mislead(mdp, data):
    """Scores drawn independently of the ground truth: the calibrated right and wrong
    Betas end alike, and theta is close to ignoring the scores."""
    rng = np.random.default_rng(0)
    noise = [NoisyTrajectory(t.states, t.actions, torch.as_tensor(rng.random(len(t))))
             for t in _simulate(mdp, 80, 5)[0]]
    cal = make_learner("rimeo-ml", mdp, obs_model="asymmetric", confidence_model="calibrated",
                       em_iterations=4)
    none = make_learner("rimeo-ml", mdp, obs_model="asymmetric", em_iterations=4)
    a, b = cal.session(noise), none.session(noise)
    beta = cal.current_model().beta
    grid = np.linspace(0.1, 0.9, 17)
    dens = scipy.stats.beta.logpdf(grid, *beta[:2].numpy()) - \
        scipy.stats.beta.logpdf(grid, *beta[2:].numpy())
    assert np.abs(dens).max() < 0.3, (beta, dens)
    assert torch.allclose(a.theta, b.theta, atol=0.15), (a.theta, b.theta)
    eq6 = Eq6(pair_obs_features(mdp), TRUTH)
    assert eq6.family == "eq6"


def test_no_confidence_model_is_no_scale(mdp, data):
    a = make_learner("rimeo-ml", mdp, confidence_model="none").session(data[0])
    b = make_learner("rimeo-ml", mdp, confidence_scale=None).session(data[0])
    assert torch.equal(a.theta, b.theta) and torch.equal(a.reliability, b.reliability)


def test_calibrate_checks_its_data(mdp, data):
    from rimeo_ppl.data import DataValidationError

    learner = make_learner("rimeo-ml", mdp, obs_model="asymmetric")
    before = {k: v.clone() for k, v in learner.state.to_arrays().items()}
    with pytest.raises(DataValidationError) as e:
        learner.calibrate(data[0][:3], data[1][:2])
    assert e.value.field == "truth"
    short = [data[1][0], type(data[1][1])(data[1][1].states[:2], data[1][1].actions[:2])]
    with pytest.raises(DataValidationError) as e:
        learner.calibrate(data[0][:2], short)
    assert e.value.field == "truth[1]"
    assert all(torch.equal(before[k], learner.state.to_arrays()[k]) for k in before)


@pytest.mark.parametrize("name, labelled_strength", [("asymmetric", 0.0), ("eq6", 10.0)])
def test_default_prior_gives_way_to_labelled_steps(mdp, data, name, labelled_strength):
    """``prior_strength=None`` (default): 10 pseudo-steps at the initial parameters; after
    ``calibrate``, a family other than Eq. 6 has the uniform prior (Eq. 6 keeps its 10)."""
    obs, truth = data
    opts = {"obs_model": name, "confidence_model": "none"}

    def run(strength, labelled):
        learner = make_learner("rimeo-ml", mdp, seed=2, prior_strength=strength, **opts)
        if labelled:
            learner.calibrate(obs[:4], truth[:4])
        learner.session(obs[4:10])
        return learner.state.to_arrays()

    for labelled, expected in ((False, 10.0), (True, labelled_strength)):
        default, explicit = run(None, labelled), run(expected, labelled)
        assert default.keys() == explicit.keys()
        for k in default:
            assert torch.equal(default[k], explicit[k]), (labelled, k)
    other = run(10.0 if labelled_strength == 0.0 else 0.0, True)  # the rule matters
    assert not torch.equal(other["theta"], run(None, True)["theta"])
