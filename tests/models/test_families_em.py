"""EM on every observation family, on a fixed policy, checked from outside the learner:

* the E-step is the exact posterior and the M-step the family's, so the marginal
  log-likelihood plus the log prior never decreases over iterations;
* at convergence the gradient of that objective w.r.t. the family's parameters vanishes
  (autograd through Pyro's ``DiscreteHMM``, an exact forward algorithm independent of
  rimeo_ppl's recursions; on the simplex of each row for the pair confusion family);
* with every step labelled, learning is supervised counting (rimeo-ml's ``calibrate``)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import scipy.special
import torch
from conftest import make_random_mdp
from eq6_reference import brute_obs_matrix

from rimeo_ppl.data import observed_batch
from rimeo_ppl.inference.posterior import ground_truth_posterior
from rimeo_ppl.learners import make_learner
from rimeo_ppl.models.families import (
    AsymmetricFeatureNoise,
    CalibratedConfidence,
    Eq6,
    PairConfusion,
)
from rimeo_ppl.models.observation import pair_obs_features
from rimeo_ppl.models.pair_hmm import pair_hmm
from rimeo_ppl.models.program import DenseChain, dense_chain, discrete_hmm, prior_predictive
from rimeo_ppl.planning import soft_policy

D = torch.float64
STRENGTH = 4.0


@pytest.fixture(scope="module")
def setup():
    mdp = make_random_mdp(4, 3, 2, horizon=None, discount=0.9, seed=11, M=3)
    theta = torch.tensor([0.8, -0.6], dtype=D)
    pp = prior_predictive(mdp.with_horizon(4), 8, [4, 3, 4, 2, 4, 4, 1, 3], theta=theta,
                          reliability=torch.tensor([0.85, 0.7, 0.9], dtype=D), seed=4)
    batch = observed_batch(mdp, pp.observed)
    truth = observed_batch(mdp, pp.ground_truth).pairs
    return mdp, soft_policy(mdp, theta), batch, truth


def _families(mdp):
    psi = pair_obs_features(mdp)
    rel = torch.tensor([0.8, 0.75, 0.8], dtype=D)
    asym = AsymmetricFeatureNoise(psi, [0.8, 0.85, 0.75], [0.2, 0.1, 0.25])
    return {
        "eq6": Eq6(psi, rel),
        "eq6-raw": Eq6(psi, rel, normalized=False),
        "asymmetric": asym,
        "asymmetric-raw": AsymmetricFeatureNoise(psi, asym.hit, asym.false_alarm, False),
        "confusion": PairConfusion(Eq6(psi, rel)),
        "confusion-asymmetric": PairConfusion(asym),
        "calibrated": CalibratedConfidence(asym, (2.0, 1.0), (1.0, 1.0)),
        "calibrated-confusion": CalibratedConfidence(PairConfusion(asym), (2.0, 1.0),
                                                     (1.0, 1.0)),
    }


NAMES = list(_families(make_random_mdp(4, 3, 2, seed=11, M=3)))


def _objective(mdp, policy, model, batch, prior, zero) -> float:
    """``log P(xi_o) + log prior`` (the prior up to a constant, as the M-step's)."""
    ll = ground_truth_posterior(mdp, policy, model, batch).log_likelihood.sum()
    return float(ll + model.expected_log_likelihood(mdp, zero, prior))


def _em(mdp, policy, model, batch, iterations, prior, tol=0.0):
    """``iterations`` EM steps (fewer once the objective moves by less than ``tol``)."""
    values = []
    for _ in range(iterations):
        post = ground_truth_posterior(mdp, policy, model, batch)
        stats = model.statistics(mdp, post.pair_marginals, batch)
        values.append(_objective(mdp, policy, model, batch, prior, 0.0 * stats))
        if len(values) > 1 and abs(values[-1] - values[-2]) < tol:
            break
        model = model.m_step(mdp, stats, prior, clip=1e-9)
    return model, values, 0.0 * stats


@pytest.mark.parametrize("name", NAMES)
def test_em_is_monotone(setup, name):
    mdp, policy, batch, _ = setup
    model = _families(mdp)[name]
    prior = model.default_prior(mdp, STRENGTH)
    _, values, _ = _em(mdp, policy, model, batch, 12, prior)
    steps = np.diff(values)
    assert np.all(steps >= -1e-9 * np.abs(values[:-1])), (name, values)
    assert values[-1] > values[0] + 1e-3  # it learns something


def _marginal(mdp, policy, model, batch):
    """``sum_n log P(xi_o^n)`` by Pyro's DiscreteHMM (differentiable in the model)."""
    chain = dense_chain(pair_hmm(mdp, policy, model), batch.max_length, batch)
    d, value = discrete_hmm(chain, batch.mask)
    return d.log_prob(value).sum()


@pytest.mark.parametrize("name", [n for n in NAMES if "confusion" not in n])
def test_gradient_vanishes_at_convergence(setup, name):
    mdp, policy, batch, _ = setup
    model = _families(mdp)[name]
    prior = model.default_prior(mdp, STRENGTH)
    model, values, zero = _em(mdp, policy, model, batch, 400, prior, tol=1e-13)
    v = model.parameter_vector().detach().clone().requires_grad_(True)
    m = model.with_parameter_vector(v)
    F = _marginal(mdp, policy, m, batch) + m.expected_log_likelihood(mdp, zero, prior)
    (grad,) = torch.autograd.grad(F, v)
    assert float(F.detach()) == pytest.approx(values[-1], abs=1e-8)  # DiscreteHMM agrees
    # the scale: the gradient at the start
    v0 = _families(mdp)[name].parameter_vector().detach().clone().requires_grad_(True)
    m0 = model.with_parameter_vector(v0)
    F0 = _marginal(mdp, policy, m0, batch) + m0.expected_log_likelihood(mdp, zero, prior)
    (grad0,) = torch.autograd.grad(F0, v0)
    assert float(grad0.abs().max()) > 0.1
    assert float(grad.abs().max()) < 1e-5, (name, len(values), grad)


def test_confusion_gradient_vanishes_on_the_simplex(setup):
    """At the EM fixed point of the pair confusion family, ``d F / d P(o | g)`` is the same
    for every ``o`` of a row (the Lagrange condition of the simplex), with ``F`` the
    marginal log-likelihood of the dense matrix plus the Dirichlet log prior."""
    mdp, policy, batch, _ = setup
    model = _families(mdp)["confusion"]
    prior = model.default_prior(mdp, STRENGTH)
    model, values, _ = _em(mdp, policy, model, batch, 400, prior, tol=1e-13)
    P = mdp.num_pairs
    theta = model.log_matrix(mdp).exp().detach().clone().requires_grad_(True)  # [g, o]
    B = model.base.log_matrix(mdp).exp()
    log_initial, log_transition = pair_hmm(mdp, policy, model).dense(batch.max_length)
    emission = torch.log(theta).t()[batch.pairs]  # [N, T, P (g)]
    chain = DenseChain(log_initial, log_transition, emission)
    d, value = discrete_hmm(chain, batch.mask)
    F = d.log_prob(value).sum() + float(prior) * (B * torch.log(theta)).sum()
    (grad,) = torch.autograd.grad(F, theta)
    tangent = grad - (theta * grad).sum(1, keepdim=True)  # the multiplier is sum theta g
    assert float(F.detach() - float(prior) * (B * torch.log(B)).sum()) == pytest.approx(
        values[-1], abs=1e-8)
    scale = float(grad.abs().max())
    assert scale > 1.0 and float((theta * tangent).detach().abs().max()) < 1e-6 * scale
    assert theta.shape == (P, P)


# ---------------------------------------------------------------- labelled steps
def _learner(mdp, model, strength):
    if isinstance(model, CalibratedConfidence):  # the learner wraps the base itself
        return make_learner("rimeo-ml", mdp, obs_model=model.base, prior_strength=strength,
                            confidence_model="calibrated")
    return make_learner("rimeo-ml", mdp, obs_model=model, prior_strength=strength,
                        confidence_model="none")


def test_all_steps_labelled_is_counting_asymmetric_raw(setup):
    mdp, _, batch, truth = setup
    model = _families(mdp)["asymmetric-raw"]
    learner = make_learner("rimeo-ml", mdp, obs_model=model, prior_strength=STRENGTH,
                           normalized=False)
    noisy, real = _trajectories(mdp, batch, truth)
    got = learner.calibrate(noisy, real)
    psi = pair_obs_features(mdp).long().numpy()
    o = psi[batch.pairs[batch.mask].numpy()]
    g = psi[truth[batch.mask].numpy()]
    h0, f0 = model.hit.numpy(), model.false_alarm.numpy()
    c = STRENGTH  # prior Beta(1 + c h0, 1 + c (1 - h0)): c pseudo-steps at the start
    hit = (((o == 1) & (g == 1)).sum(0) + c * h0) / ((g == 1).sum(0) + c)
    fa = (((o == 1) & (g == 0)).sum(0) + c * f0) / ((g == 0).sum(0) + c)
    assert np.allclose(got.hit.numpy(), hit, rtol=0, atol=1e-12)
    assert np.allclose(got.false_alarm.numpy(), fa, rtol=0, atol=1e-12)


def test_all_steps_labelled_is_counting_confusion(setup):
    mdp, _, batch, truth = setup
    model = _families(mdp)["confusion"]
    learner = _learner(mdp, model, STRENGTH)
    got = learner.calibrate(*_trajectories(mdp, batch, truth))
    P = mdp.num_pairs
    counts = np.zeros((P, P))
    np.add.at(counts, (truth[batch.mask].numpy(), batch.pairs[batch.mask].numpy()), 1.0)
    B = brute_obs_matrix(mdp, model.base.reliability.numpy())
    want = (counts + STRENGTH * B) / (counts.sum(1, keepdims=True) + STRENGTH)
    assert np.allclose(got.log_matrix(mdp).exp().numpy(), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["eq6", "asymmetric"])
def test_all_steps_labelled_is_the_complete_data_maximizer(setup, name):
    """Normalized families: the maximizer of the complete-data log-likelihood (the dense
    matrix read at the labelled (truth, observation) cells) plus the Beta priors."""
    mdp, _, batch, truth = setup
    model = _families(mdp)[name]
    got = _learner(mdp, model, STRENGTH).calibrate(*_trajectories(mdp, batch, truth))
    g, o = truth[batch.mask], batch.pairs[batch.mask]
    prior = model.default_prior(mdp, STRENGTH).numpy()
    x0 = model.parameter_vector().numpy()

    def neg(z):
        x = 1 / (1 + np.exp(-z))
        m = model.with_parameter_vector(torch.as_tensor(x, dtype=D))
        ll = float(m.log_matrix(mdp)[g, o].sum())
        a, b = prior[0::2].reshape(-1), prior[1::2].reshape(-1)
        return -(ll + (a - 1) @ np.log(x) + (b - 1) @ np.log(1 - x))

    res = scipy.optimize.minimize(neg, np.log(x0 / (1 - x0)), method="BFGS",
                                  options={"gtol": 1e-9})
    assert np.allclose(got.parameter_vector().numpy(), 1 / (1 + np.exp(-res.x)), atol=1e-5)


def test_all_steps_labelled_calibrates_the_scores(setup):
    """The two Betas are the weighted maximum-likelihood fits of the right and the wrong
    steps' scores (plus the prior's pseudo-steps)."""
    mdp, _, batch, truth = setup
    model = _families(mdp)["calibrated"]
    rng = np.random.default_rng(0)  # scores that are not the kernel: Betas by side
    right = (truth == batch.pairs).numpy()
    conf = np.where(right, rng.beta(4.0, 1.5, right.shape), rng.beta(1.5, 3.0, right.shape))
    batch = type(batch)(batch.pairs, batch.mask, batch.lengths,
                        torch.as_tensor(conf, dtype=D).masked_fill(~batch.mask, float("nan")))
    got = _learner(mdp, model, 0.0).calibrate(*_trajectories(mdp, batch, truth))
    have = batch.mask & batch.has_confidence
    c = batch.confidence[have].clamp(1e-6, 1 - 1e-6).numpy()
    right = (truth == batch.pairs)[have].numpy()
    for side, ab in ((right, got.beta[:2]), (~right, got.beta[2:])):
        x = c[side]

        def neg(z, x=x):
            a, b = np.exp(z)
            return -((a - 1) * np.log(x).sum() + (b - 1) * np.log1p(-x).sum()
                     - len(x) * scipy.special.betaln(a, b))

        res = scipy.optimize.minimize(neg, np.zeros(2), method="BFGS",
                                      options={"gtol": 1e-10})
        assert np.allclose(ab.numpy(), np.exp(res.x), rtol=1e-4)


def _trajectories(mdp, batch, truth):
    from rimeo_ppl.data import NoisyTrajectory, Trajectory

    vp = mdp.valid_pairs
    noisy, real = [], []
    for n in range(batch.num_trajectories):
        L = int(batch.lengths[n])
        o, g = batch.pairs[n, :L], truth[n, :L]
        noisy.append(NoisyTrajectory(vp[o, 0], vp[o, 1], batch.confidence[n, :L]))
        real.append(Trajectory(vp[g, 0], vp[g, 1]))
    return noisy, real
