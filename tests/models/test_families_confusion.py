"""The pair confusion family: its sparse statistics (the algebra sessions use), its
per-step likelihood against the dense ``[P, P]`` matrix written by loops, its M-step
against scipy's maximizer on the simplex, and its draws against the matrix."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import scipy.special
import torch
from conftest import make_random_mdp
from eq6_reference import brute_obs_matrix
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rimeo_ppl.data import ObservedBatch, observed_batch
from rimeo_ppl.errors import RimeoError
from rimeo_ppl.mdp import MDPValidationError
from rimeo_ppl.models.families import (
    AsymmetricFeatureNoise,
    CalibratedConfidence,
    Eq6,
    PairConfusion,
    PairCounts,
    family_from_name,
)
from rimeo_ppl.models.observation import pair_obs_features
from rimeo_ppl.models.program import prior_predictive

D = torch.float64
TOL = 1e-12
REL = [0.9, 0.75, 0.97, 0.8]


@pytest.fixture(scope="module")
def mdp():
    return make_random_mdp(4, 3, 2, horizon=None, discount=0.9, seed=5, M=4)


def _data(mdp, seed=2, n=6):
    pm = mdp.with_horizon(4)
    pp = prior_predictive(pm, n, 4, theta=torch.tensor([0.5, -1.0], dtype=D),
                          reliability=torch.full((4,), 0.8, dtype=D), seed=seed)
    batch = observed_batch(mdp, pp.observed)
    rng = np.random.default_rng(seed)
    w = torch.as_tensor(rng.dirichlet(np.ones(mdp.num_pairs) * 0.5, size=batch.pairs.shape),
                        dtype=D) * batch.mask.unsqueeze(-1)
    return batch, w


def _dense_counts(stats: PairCounts) -> np.ndarray:
    P = stats.num_pairs
    out = np.zeros((P, P))
    for k, v in zip(stats.keys.tolist(), stats.values.tolist(), strict=True):
        out[k // P, k % P] += v
    return out


def _dense_model(mdp, model: PairConfusion) -> np.ndarray:
    """``P(o | g)`` ``[g, o]``: ``lambda_g b_g(o) + c_g(o)`` with the Eq. 6 base by loops."""
    B = brute_obs_matrix(mdp, model.base.reliability.numpy())
    if model.row_weight is None:
        return B
    return model.row_weight.numpy()[:, None] * B + _dense_counts(model.cells)


def _fitted(mdp, scale=3.0, strength=4.0, seed=2):
    batch, w = _data(mdp, seed)
    model = PairConfusion(Eq6(pair_obs_features(mdp), torch.tensor(REL, dtype=D)))
    stats = scale * model.statistics(mdp, w, batch)
    return model, stats, model.m_step(mdp, stats, model.default_prior(mdp, strength)), batch


# ---------------------------------------------------------------- statistics
def test_statistics_count_each_cell(mdp):
    batch, w = _data(mdp)
    model = PairConfusion(Eq6(pair_obs_features(mdp), torch.tensor(REL, dtype=D)),
                          min_count=0.0)
    got = model.statistics(mdp, w, batch)
    P = mdp.num_pairs
    want = np.zeros((P, P))
    for n, t in zip(*batch.mask.nonzero(as_tuple=True), strict=True):
        want[:, int(batch.pairs[n, t])] += w[n, t].numpy()
    assert np.allclose(_dense_counts(got), want, rtol=0, atol=TOL)
    assert bool((got.keys[1:] > got.keys[:-1]).all()) and bool((got.values > 0).all())
    model.check_statistics(mdp, got)
    # min_count: the cells under it are left out, the others kept exactly
    cut = float(np.quantile(want[want > 0], 0.3))
    kept = PairConfusion(model.base, min_count=cut).statistics(mdp, w, batch)
    assert np.array_equal(_dense_counts(kept), np.where(want > cut, _dense_counts(got), 0.0))
    # labelled steps: one-hot marginals, so each cell counts its (truth, observation) steps
    truth = batch.pairs.flip(0)
    labelled = model.complete_statistics(mdp, batch, truth)
    want = np.zeros((P, P))
    for n, t in zip(*batch.mask.nonzero(as_tuple=True), strict=True):
        want[int(truth[n, t]), int(batch.pairs[n, t])] += 1
    assert np.array_equal(_dense_counts(labelled), want)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 5.0), st.floats(0.0, 5.0))
def test_counts_scale_and_add_as_dense_matrices(seed, a, b):
    rng = np.random.default_rng(seed)
    P = int(rng.integers(1, 7))

    def draw():
        keys = np.sort(rng.choice(P * P, size=int(rng.integers(0, P * P + 1)), replace=False))
        return PairCounts(torch.as_tensor(keys, dtype=torch.long),
                          torch.as_tensor(rng.random(len(keys)) + 0.01, dtype=D), P)

    x, y = draw(), draw()
    z = a * x + y * b
    assert np.allclose(_dense_counts(z), a * _dense_counts(x) + b * _dense_counts(y),
                       rtol=1e-14, atol=1e-14)
    assert bool((z.keys[1:] > z.keys[:-1]).all())
    assert np.allclose(_dense_counts(sum([x, y])), _dense_counts(x + y))
    back = PairCounts.from_arrays(z.to_arrays())
    assert torch.equal(back.keys, z.keys) and torch.equal(back.values, z.values)
    assert np.allclose(z.row_totals().numpy(), _dense_counts(z).sum(1))


def test_check_statistics_names_the_bad_field(mdp):
    model = family_from_name("confusion", mdp, torch.full((4,), 0.9, dtype=D), True)
    P = mdp.num_pairs
    bad = [(PairCounts(torch.tensor([3, 1]), torch.ones(2, dtype=D), P), "keys"),
           (PairCounts(torch.tensor([P * P]), torch.ones(1, dtype=D), P), "keys"),
           (PairCounts(torch.tensor([1]), -torch.ones(1, dtype=D), P), "values"),
           (PairCounts(torch.tensor([1]), torch.ones(1, dtype=D), P + 1), "num_pairs"),
           (torch.zeros(3, dtype=D), "obs_statistics")]
    for stats, field in bad:
        with pytest.raises(RimeoError) as e:
            model.check_statistics(mdp, stats)
        assert field in e.value.field
    with pytest.raises(MDPValidationError):  # the Dirichlet is centred on a normalized row
        PairConfusion(Eq6(pair_obs_features(mdp), torch.tensor(REL, dtype=D), False))
    with pytest.raises(MDPValidationError):
        PairConfusion(CalibratedConfidence(model.base))
    calibrated = CalibratedConfidence(model)
    with pytest.raises(RimeoError):
        calibrated.check_statistics(mdp, torch.zeros(7, dtype=D))
    with pytest.raises(MDPValidationError):
        family_from_name("confusion", mdp, torch.full((4,), 0.9, dtype=D), False)


# ---------------------------------------------------------------- likelihood
def test_likelihood_is_the_dense_matrix_and_never_builds_it(mdp, monkeypatch):
    _, _, model, batch = _fitted(mdp)
    dense = _dense_model(mdp, model)
    assert np.allclose(dense.sum(1), 1.0, rtol=0, atol=1e-12)  # the normalizer is 1
    monkeypatch.setattr(PairConfusion, "log_matrix", None)  # per step, never [P, P]
    got = model.log_prob(mdp, batch.pairs)
    assert got.shape == (*batch.pairs.shape, mdp.num_pairs)
    want = np.log(dense[:, batch.pairs.numpy()]).transpose(1, 2, 0)
    assert np.allclose(got.numpy(), want, rtol=0, atol=TOL)
    # the untrained family is its base
    base = model.base
    assert torch.allclose(PairConfusion(base).log_prob(mdp, batch.pairs),
                          base.log_prob(mdp, batch.pairs), rtol=0, atol=TOL)
    # parameters round-trip through the flat vector
    again = model.with_parameter_vector(model.parameter_vector())
    assert torch.equal(again.log_prob(mdp, batch.pairs), got)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10_000), st.booleans())
def test_likelihood_on_random_mdps(seed, asymmetric):
    mdp = make_random_mdp(3, 3, 2, horizon=None, seed=seed, M=3)
    psi = pair_obs_features(mdp)
    rng = np.random.default_rng(seed)
    base = (AsymmetricFeatureNoise(psi, rng.uniform(0.6, 0.99, 3), rng.uniform(0.01, 0.4, 3))
            if asymmetric else Eq6(psi, torch.as_tensor(rng.uniform(0.5, 0.99, 3))))
    P = mdp.num_pairs
    o = torch.as_tensor(rng.integers(0, P, size=(5, 3)))
    w = torch.as_tensor(rng.dirichlet(np.ones(P), size=(5, 3)), dtype=D)
    batch = ObservedBatch(o, torch.ones(5, 3, dtype=torch.bool), torch.full((5,), 3),
                          torch.full((5, 3), np.nan, dtype=D))
    model = PairConfusion(base)
    new = model.m_step(mdp, model.statistics(mdp, w, batch), torch.tensor(2.0, dtype=D))
    B = base.log_matrix(mdp).exp().numpy()
    want = new.row_weight.numpy()[:, None] * B + _dense_counts(new.cells)
    assert np.allclose(want.sum(1), 1.0, atol=1e-12)
    got = new.log_prob(mdp, torch.arange(P)).T.exp().numpy()  # [g, o]
    assert np.allclose(got, want, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- M-step
def test_m_step_is_the_numeric_maximizer(mdp):
    model, stats, new, _ = _fitted(mdp, strength=4.0)
    alpha = 4.0
    B = brute_obs_matrix(mdp, REL)
    N = _dense_counts(stats)
    P = mdp.num_pairs
    for g in range(P):  # each row: maximize sum (n + alpha b) log softmax(z)
        def neg(z, g=g):
            logq = z - scipy.special.logsumexp(z)
            return -((N[g] + alpha * B[g]) @ logq)

        res = scipy.optimize.minimize(neg, np.zeros(P), method="BFGS",
                                      options={"gtol": 1e-12})
        want = scipy.special.softmax(res.x)
        assert np.allclose(_dense_model(mdp, new)[g], want, rtol=0, atol=2e-7)
    # the objective is the dense one: counts, plus the Dirichlet around the base row
    theta = _dense_model(mdp, new)
    dense = (N * np.log(theta)).sum() + alpha * (B * np.log(theta / B)).sum()
    got = new.expected_log_likelihood(mdp, stats, torch.tensor(alpha, dtype=D))
    assert float(got) == pytest.approx(dense, rel=1e-12)
    assert float(got) >= float(model.expected_log_likelihood(mdp, stats, torch.tensor(
        alpha, dtype=D)))
    # no prior: the empirical rows where visited (clip keeps a floor on the base)
    ml = model.m_step(mdp, stats, None, clip=1e-9)
    rows = N.sum(1) > 0
    assert np.allclose(_dense_model(mdp, ml)[rows], (N / N.sum(1, keepdims=True))[rows],
                       rtol=0, atol=1e-8)


def test_draws_follow_the_matrix(mdp):
    _, _, model, _ = _fitted(mdp)
    dense = _dense_model(mdp, model)
    P, n = mdp.num_pairs, 40_000
    g = torch.arange(P).repeat_interleave(n)
    o = model.sample(mdp, g, seed=0)
    freq = np.zeros((P, P))
    np.add.at(freq, (g.numpy(), o.numpy()), 1.0 / n)
    # 5 standard errors of a frequency (at most 0.0025 here)
    assert np.all(np.abs(freq - dense) <= 5 * np.sqrt(dense * (1 - dense) / n) + 1e-12)
    assert torch.equal(model.sample(mdp, g, seed=0), o)
