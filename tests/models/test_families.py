"""Learnable observation families: every per-step likelihood and normalizer against the
dense brute-force form (loops over pairs and features), every M-step against scipy's
maximizer of the expected complete-data log-likelihood, and the statistics against
counting in loops."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.optimize
import scipy.stats
import torch
from conftest import make_random_mdp

from rimeo_ppl.data import observed_batch
from rimeo_ppl.mdp import MDPValidationError
from rimeo_ppl.models import families
from rimeo_ppl.models.families import (
    AsymmetricFeatureNoise,
    CalibratedConfidence,
    Eq6,
    table_log_normalizer,
    table_log_rows,
)
from rimeo_ppl.models.observation import FeatureNoise, kernel_log_rows, pair_obs_features
from rimeo_ppl.models.program import prior_predictive

D = torch.float64
TOL = 1e-10


def _psi(P, M, seed):
    rng = np.random.default_rng(seed)
    return torch.as_tensor(rng.random((P, M)) < 0.5, dtype=D)


def _tables(M, seed, impossible=False):
    rng = np.random.default_rng(seed)
    t = np.log(rng.random((M, 2, 2)) * 0.9 + 0.05)
    if impossible:
        t[0, 1, 0] = -np.inf
        t[2, 0, 1] = -np.inf
    return torch.as_tensor(t, dtype=D)


def _dense_rows(psi, psi_o, table):
    out = np.zeros((psi_o.shape[0], psi.shape[0]))
    for i, o in enumerate(psi_o.long().tolist()):
        for g, row in enumerate(psi.long().tolist()):
            out[i, g] = sum(float(table[j, o[j], row[j]]) for j in range(len(o)))
    return out


@pytest.mark.parametrize("impossible", [False, True])
def test_table_rows_match_the_dense_kernel(impossible):
    psi = _psi(9, 4, 1)
    t = _tables(4, 2, impossible)
    got = table_log_rows(psi, psi[[0, 3, 5, 8]], t)
    want = _dense_rows(psi, psi[[0, 3, 5, 8]], t)
    assert np.array_equal(np.isneginf(got.numpy()), np.isneginf(want))
    fin = np.isfinite(want)
    assert np.allclose(got.numpy()[fin], want[fin], rtol=0, atol=TOL)
    # leading dims of the observations, batched tables
    lead = table_log_rows(psi, psi[torch.tensor([[0, 3], [5, 8]])], t)
    assert lead.shape == (2, 2, 9) and torch.equal(lead.reshape(4, 9), got)
    batched = table_log_rows(psi, psi[[0, 3]], torch.stack([t, t.flip(-1)]))
    assert batched.shape == (2, 2, 9) and torch.equal(batched[0], got[:2])


def test_eq6_table_is_the_eq6_kernel():
    psi = _psi(12, 5, 3)
    p = torch.tensor([0.9, 0.7, 1.0, 0.0, 0.6], dtype=D)
    got = table_log_rows(psi, psi, families._eq6_table(p))
    want = kernel_log_rows(psi, psi, p)
    assert torch.equal(torch.isneginf(got), torch.isneginf(want))
    fin = torch.isfinite(want)
    assert torch.allclose(got[fin], want[fin], rtol=0, atol=TOL)


@pytest.mark.parametrize("path", ["cube", "direct"])
def test_table_normalizer_matches_the_dense_sum(path, monkeypatch):
    if path == "direct":
        monkeypatch.setattr(families, "_MAX_CUBE", 0)
        monkeypatch.setattr(families, "_BLOCK", 7)  # several blocks of rows
    M = 4
    # every vector of {0,1}^4 at least once (the cube path), duplicates
    codes = torch.tensor(list(itertools.product([0, 1], repeat=M)), dtype=D)
    psi = torch.cat([codes, codes[[1, 5, 5, 9]]])
    for impossible in (False, True):
        t = _tables(M, 4, impossible)
        got = table_log_normalizer(psi, t)
        want = scipy.special.logsumexp(_dense_rows(psi, psi, t.numpy()), axis=0)
        assert np.allclose(got.numpy(), want, rtol=0, atol=TOL)
        batched = table_log_normalizer(psi, torch.stack([t, t.flip(-2)]))
        assert torch.allclose(batched[0], got, rtol=0, atol=TOL)


def test_table_normalizer_is_eq6s_normalizer():
    from rimeo_ppl.models.observation import log_normalizer

    psi = _psi(20, 5, 6)
    p = torch.tensor([0.9, 0.7, 0.8, 0.55, 0.99], dtype=D)
    assert torch.allclose(table_log_normalizer(psi, families._eq6_table(p)),
                          log_normalizer(psi, p), rtol=0, atol=TOL)


@pytest.fixture(scope="module")
def mdp():
    return make_random_mdp(4, 3, 2, horizon=None, discount=0.9, seed=5, M=4)


def _asym(mdp, normalized=True):
    return AsymmetricFeatureNoise(pair_obs_features(mdp), [0.9, 0.75, 0.97, 0.8],
                                  [0.05, 0.2, 0.01, 0.3], normalized)


def _dense_asym(mdp, model):
    """``log P(o | g)`` ``[P (g), P (o)]`` by loops."""
    psi = pair_obs_features(mdp).long().tolist()
    h, f = model.hit.tolist(), model.false_alarm.tolist()
    P, M = len(psi), len(h)
    k = np.zeros((P, P))
    for g, o in itertools.product(range(P), range(P)):
        for j in range(M):
            q1 = h[j] if psi[g][j] else f[j]
            k[g, o] += np.log(q1 if psi[o][j] else 1 - q1)
    if model.normalized:
        k -= scipy.special.logsumexp(k, axis=1, keepdims=True)
    return k


@pytest.mark.parametrize("normalized", [True, False])
def test_asymmetric_likelihood_matches_the_dense_form(mdp, normalized):
    model = _asym(mdp, normalized)
    want = _dense_asym(mdp, model)
    assert np.allclose(model.log_matrix(mdp).numpy(), want, rtol=0, atol=TOL)
    obs = torch.tensor([[0, 2], [4, 1]])
    assert torch.allclose(model.log_prob(mdp, obs), torch.as_tensor(want.T[obs.numpy()]),
                          rtol=0, atol=TOL)
    if normalized:
        assert torch.allclose(model.log_matrix(mdp).logsumexp(-1),
                              torch.zeros(mdp.num_pairs, dtype=D), atol=TOL)
        g = torch.arange(mdp.num_pairs).repeat(400)
        draws = model.sample(mdp, g, seed=0)
        assert ((draws >= 0) & (draws < mdp.num_pairs)).all()
        # the empirical P(o | g) pooled over g is near the model's
        freq = np.bincount(draws.numpy(), minlength=mdp.num_pairs) / draws.numel()
        assert np.abs(freq - np.exp(want).mean(0)).max() < 0.03


def test_asymmetric_with_f_equal_1_minus_h_is_eq6(mdp):
    h = torch.tensor([0.9, 0.75, 0.97, 0.8], dtype=D)
    a = AsymmetricFeatureNoise(pair_obs_features(mdp), h, 1 - h)
    e = Eq6(pair_obs_features(mdp), h)
    assert torch.allclose(a.log_matrix(mdp), e.log_matrix(mdp), rtol=0, atol=TOL)


def test_asymmetric_rejects_bad_rates(mdp):
    psi = pair_obs_features(mdp)
    with pytest.raises(MDPValidationError) as e:
        AsymmetricFeatureNoise(psi, [0.9] * 4, [0.1, 0.2, 1.5, 0.1])
    assert e.value.field == "false_alarm"
    with pytest.raises(MDPValidationError):
        AsymmetricFeatureNoise(psi, [0.9] * 3, [0.1] * 4)
    with pytest.raises(MDPValidationError):
        AsymmetricFeatureNoise(None, 0.9, 0.1)


# ---------------------------------------------------------------- statistics
@pytest.fixture(scope="module")
def posterior_like(mdp):
    """A batch of observed trajectories (ragged, some scores missing) and random
    posterior marginals on its real steps."""
    pm = mdp.with_horizon(4)
    pp = prior_predictive(pm, 6, [4, 2, 3, 4, 1, 3], theta=torch.tensor([0.5, -1.0], dtype=D),
                          reliability=torch.full((4,), 0.8, dtype=D), seed=2)
    batch = observed_batch(mdp, pp.observed)
    conf = batch.confidence.clone()
    conf[0, 1] = float("nan")
    batch = type(batch)(batch.pairs, batch.mask, batch.lengths, conf)
    rng = np.random.default_rng(3)
    w = torch.as_tensor(rng.dirichlet(np.ones(mdp.num_pairs) * 0.5, size=batch.pairs.shape),
                        dtype=D) * batch.mask.unsqueeze(-1)
    truth = observed_batch(mdp, pp.ground_truth).pairs
    return batch, w, truth


def test_asymmetric_statistics_count_the_four_cells(mdp, posterior_like):
    batch, w, _ = posterior_like
    model = _asym(mdp)
    psi = pair_obs_features(mdp).long().numpy()
    M, P = 4, mdp.num_pairs
    want = np.zeros((4, M))
    visits = np.zeros(P)
    for n, t in zip(*batch.mask.nonzero(as_tuple=True), strict=True):
        o = psi[int(batch.pairs[n, t])]
        for g in range(P):
            visits[g] += float(w[n, t, g])
            for j in range(M):
                cell = {(1, 1): 0, (0, 1): 1, (1, 0): 2, (0, 0): 3}[(o[j], psi[g, j])]
                want[cell, j] += float(w[n, t, g])
    got = model.statistics(mdp, w, batch)
    assert got.shape == (model.statistics_size(mdp),)
    assert np.allclose(got.numpy(), np.concatenate([want.reshape(-1), visits]), atol=TOL)


def test_complete_statistics_are_one_hot_marginals(mdp, posterior_like):
    batch, _, truth = posterior_like
    model = CalibratedConfidence(_asym(mdp))
    got = model.complete_statistics(mdp, batch, truth)
    onehot = torch.nn.functional.one_hot(truth, mdp.num_pairs).to(D) * batch.mask[..., None]
    assert torch.equal(got, model.statistics(mdp, onehot, batch))
    # the calibration statistics count right and wrong scored steps
    have = batch.has_confidence
    right = (truth == batch.pairs) & have
    assert float(got[-6]) == float(right.sum()) and float(got[-3]) == float(
        (have & ~right).sum())


# ---------------------------------------------------------------- M-steps
def _asym_objective_np(mdp, stats, prior, x, normalized):
    M = 4
    h, f = x[:M], x[M:]
    n11, n01, n10, n00, visits = np.split(stats, [M, 2 * M, 3 * M, 4 * M])
    val = n11 @ np.log(h) + n01 @ np.log(1 - h) + n10 @ np.log(f) + n00 @ np.log(1 - f)
    if normalized:
        model = AsymmetricFeatureNoise(pair_obs_features(mdp), h, f, True)
        k = _dense_asym(mdp, AsymmetricFeatureNoise(model.obs_features, h, f, False))
        val -= visits @ scipy.special.logsumexp(k, axis=1)
    a_h, b_h, a_f, b_f = prior
    return val + (a_h - 1) @ np.log(h) + (b_h - 1) @ np.log(1 - h) + (a_f - 1) @ np.log(f) \
        + (b_f - 1) @ np.log(1 - f)


@pytest.mark.parametrize("normalized", [True, False])
def test_asymmetric_m_step_is_the_numeric_maximizer(mdp, posterior_like, normalized):
    batch, w, _ = posterior_like
    model = _asym(mdp, normalized)
    stats = 3.0 * model.statistics(mdp, w, batch)
    prior = model.default_prior(mdp, 4.0)
    new = model.m_step(mdp, stats, prior, clip=1e-6)
    s, pr = stats.numpy(), prior.numpy()

    def neg(z):
        return -_asym_objective_np(mdp, s, pr, 1 / (1 + np.exp(-z)), normalized)

    z0 = np.log(model.parameter_vector().numpy() / (1 - model.parameter_vector().numpy()))
    res = scipy.optimize.minimize(neg, z0, method="BFGS", options={"gtol": 1e-10})
    want = 1 / (1 + np.exp(-res.x))
    assert np.allclose(new.parameter_vector().numpy(), want, atol=2e-6), (new, want)
    assert float(new.expected_log_likelihood(mdp, stats, prior)) == pytest.approx(
        -res.fun, rel=1e-9)


def test_eq6_m_step_is_the_numeric_maximizer(mdp, posterior_like):
    batch, w, _ = posterior_like
    model = Eq6(pair_obs_features(mdp), torch.full((4,), 0.8, dtype=D))
    stats = 3.0 * model.statistics(mdp, w, batch)
    prior = model.default_prior(mdp, 4.0)
    new = model.m_step(mdp, stats, prior, clip=1e-6)
    psi = pair_obs_features(mdp)

    def neg(z):
        p = torch.as_tensor(1 / (1 + np.exp(-z)), dtype=D)
        return -float(Eq6(psi, p).expected_log_likelihood(mdp, stats, prior))

    res = scipy.optimize.minimize(neg, np.zeros(4), method="BFGS", options={"gtol": 1e-10})
    assert np.allclose(new.reliability.numpy(), 1 / (1 + np.exp(-res.x)), atol=2e-6)
    # the objective is the dense one: agreements, minus visits of log Z, plus the prior
    p = new.reliability
    agree, disagree, visits = stats.split([4, 4, mdp.num_pairs])
    dense = FeatureNoise(psi, p).log_matrix(mdp)
    logz = (FeatureNoise(psi, p, normalized=False).log_matrix(mdp)).logsumexp(-1)
    want = agree @ p.log() + disagree @ (1 - p).log() - visits @ logz \
        + (prior[0] - 1) @ p.log() + (prior[1] - 1) @ (1 - p).log()
    assert float(new.expected_log_likelihood(mdp, stats, prior)) == pytest.approx(
        float(want), rel=1e-10)
    assert dense.shape == (mdp.num_pairs, mdp.num_pairs)


def test_calibrated_likelihood_and_m_step(mdp, posterior_like):
    batch, w, _ = posterior_like
    base = _asym(mdp)
    model = CalibratedConfidence(base, (3.0, 1.5), (1.2, 2.0))
    o, c = batch.pairs, batch.confidence
    got = model.log_prob(mdp, o, c)
    want = base.log_prob(mdp, o).numpy().copy()
    for n, t in itertools.product(range(o.shape[0]), range(o.shape[1])):
        if torch.isnan(c[n, t]):
            continue
        x = float(c[n, t].clamp(1e-6, 1 - 1e-6))
        for g in range(mdp.num_pairs):
            ab = (3.0, 1.5) if g == int(o[n, t]) else (1.2, 2.0)
            want[n, t, g] += scipy.stats.beta.logpdf(x, *ab)
    assert np.allclose(got.numpy(), want, rtol=0, atol=TOL)
    assert torch.equal(model.log_prob(mdp, o), base.log_prob(mdp, o))
    # M-step: the base family's, and each Beta the weighted maximum likelihood
    stats = model.statistics(mdp, w, batch)
    prior = model.default_prior(mdp, 2.0)
    new = model.m_step(mdp, stats, prior)
    assert torch.allclose(new.base.parameter_vector(),
                          base.m_step(mdp, stats[:-6], prior[0]).parameter_vector(), atol=1e-12)
    s = (stats[-6:] + prior[1]).numpy()
    for side, ab in ((0, new.beta[:2]), (1, new.beta[2:])):
        W, slc, sl1c = s[3 * side:3 * side + 3]

        def neg(z, W=W, slc=slc, sl1c=sl1c):
            a, b = np.exp(z)
            return -((a - 1) * slc + (b - 1) * sl1c - W * scipy.special.betaln(a, b))

        res = scipy.optimize.minimize(neg, np.zeros(2), method="BFGS",
                                      options={"gtol": 1e-10})
        assert np.allclose(ab.numpy(), np.exp(res.x), rtol=1e-5)
    # parameters round trip
    again = model.with_parameter_vector(model.parameter_vector())
    assert torch.equal(again.log_prob(mdp, o, c), got)
