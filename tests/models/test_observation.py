"""Observation models: the factored Eq. 6 emissions and normalizer against dense loops."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from eq6_reference import brute_obs_matrix
from hypothesis import given, settings
from hypothesis import strategies as st

from rimeo_ppl.mdp import MDPValidationError, TabularMDP
from rimeo_ppl.models.observation import (
    ConfidenceEvidence,
    FeatureNoise,
    KnownObservation,
    Perfect,
    _normalizer_by_axes,
    _normalizer_direct,
    log_normalizer,
    pair_obs_features,
)

DTYPE = torch.float64


def obs_mdp(S=5, A=3, M=4, seed=0, disallow=0.3, psi=None):
    rng = np.random.default_rng(seed)
    allowed = rng.random((S, A)) >= disallow
    allowed[np.arange(S), rng.integers(A, size=S)] = True
    T = rng.dirichlet(np.ones(S), size=(S, A))
    if psi is None:
        psi = (rng.random((S, A, M)) < 0.5).astype(float)
    return TabularMDP(T, rng.normal(size=(S, A, 2)), np.ones(S) / S, 0.9, obs_features=psi,
                      allowed=allowed)


@settings(max_examples=40, deadline=None)
@given(S=st.integers(1, 6), A=st.integers(1, 3), M=st.integers(1, 6),
       seed=st.integers(0, 10**6), normalized=st.booleans(),
       edge=st.sampled_from(["interior", "ones", "zeros"]))
def test_factored_emissions_equal_dense_loops(S, A, M, seed, normalized, edge):
    """log_prob per observed step equals the loop form of Eq. 6 (masks, p in {0, 1})."""
    mdp = obs_mdp(S, A, M, seed)
    rng = np.random.default_rng(seed + 1)
    p = rng.uniform(0.05, 0.95, size=M)
    if edge == "ones":
        p[0] = 1.0
    elif edge == "zeros":
        p[-1] = 0.0
    ref = brute_obs_matrix(mdp, p, normalized=False)  # [g, o] raw kernel
    with np.errstate(divide="ignore", invalid="ignore"):
        if normalized:
            ref = ref / ref.sum(1, keepdims=True)
        log_ref = np.log(ref)
    model = FeatureNoise(reliability=p, normalized=normalized)
    P = mdp.num_pairs
    got = model.log_prob(mdp, torch.arange(P)).t()  # [g, o]
    finite = np.isfinite(log_ref)
    assert np.array_equal(torch.isfinite(got).numpy(), finite)
    np.testing.assert_allclose(got.numpy()[finite], log_ref[finite], rtol=0, atol=1e-12)
    assert not torch.isnan(got).any()
    # any shape of observed indices: [..., P]
    o = torch.as_tensor(rng.integers(P, size=(2, 3)))
    torch.testing.assert_close(model.log_prob(mdp, o), got.t()[o], rtol=0, atol=1e-13)


@pytest.mark.parametrize("M,identity", [(3, False), (9, True), (12, False)])
def test_normalizer_both_methods_equal_direct_sum(M, identity):
    """The axis-by-axis and the blocked direct normalizer agree with sum_o k(o, g)."""
    S, A = 8, 2
    rng = np.random.default_rng(M)
    psi = (rng.random((S, A, M)) < 0.5).astype(float)
    if identity:  # an identity code over the pairs: many distinct vectors
        code = np.arange(S * A).reshape(S, A)
        psi[..., :4] = (code[..., None] >> np.arange(4)) & 1
    mdp = obs_mdp(S, A, M, psi=psi, disallow=0.0)
    p = torch.as_tensor(rng.uniform(0.6, 0.99, size=M))
    ref = np.log(brute_obs_matrix(mdp, p.numpy(), normalized=False).sum(1))
    psiP = pair_obs_features(mdp)
    uniq, inv, cnt = torch.unique(psiP, dim=0, return_inverse=True, return_counts=True)
    for fn in (_normalizer_by_axes, _normalizer_direct):
        got = fn(uniq, cnt.double().log(), p)[inv]
        np.testing.assert_allclose(got.numpy(), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(log_normalizer(psiP, p).numpy(), ref, rtol=0, atol=1e-12)
    # batched reliabilities [B, M]
    pb = torch.stack([p, p.flip(0)])
    ref2 = np.log(brute_obs_matrix(mdp, pb[1].numpy(), normalized=False).sum(1))
    np.testing.assert_allclose(log_normalizer(psiP, pb)[1].numpy(), ref2, atol=1e-12)


def test_gradients_finite_at_the_boundary_and_match_finite_differences():
    mdp = obs_mdp(seed=2)
    for p0 in ([1.0, 0.7, 0.8, 0.9], [0.6, 0.7, 0.8, 0.9]):
        p = torch.tensor(p0, dtype=DTYPE, requires_grad=True)
        lp = FeatureNoise(reliability=p).log_prob(mdp, torch.arange(mdp.num_pairs))
        out = lp[torch.isfinite(lp)].sum()
        (g,) = torch.autograd.grad(out, p)
        assert torch.isfinite(g).all()
    p = torch.tensor([0.6, 0.7, 0.8, 0.9], dtype=DTYPE, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda q: FeatureNoise(reliability=q).log_prob(mdp, torch.tensor([0, 3])), (p,))


def test_sampling_follows_the_rows():
    mdp = obs_mdp(seed=4)
    p = [0.7, 0.9, 0.6, 0.95]
    model = FeatureNoise(reliability=p)
    O = torch.as_tensor(brute_obs_matrix(mdp, p))
    g = torch.full((40000,), 2)
    o = model.sample(mdp, g, seed=0)
    freq = torch.bincount(o, minlength=mdp.num_pairs).double() / o.numel()
    assert 0.5 * (freq - O[2]).abs().sum() < 0.02
    assert torch.equal(model.sample(mdp, g[:50], seed=3), model.sample(mdp, g[:50], seed=3))
    # a zero-probability observation is never drawn
    hard = FeatureNoise(reliability=[1.0, 0.5, 0.5, 0.5])
    o = hard.sample(mdp, g[:2000], seed=1)
    psi = pair_obs_features(mdp)
    assert torch.all(psi[o, 0] == psi[2, 0])
    with pytest.raises(MDPValidationError):
        FeatureNoise(reliability=[0.9] * 4, normalized=False).sample(mdp, g[:3])


def test_confidence_evidence_adds_a_normal_reading_of_the_kernel():
    mdp = obs_mdp(seed=5)
    p = [0.7, 0.9, 0.6, 0.95]
    base = FeatureNoise(reliability=p)
    ev = ConfidenceEvidence(base, 0.5)
    o = torch.tensor([1, 4, 0])
    c = torch.tensor([0.3, float("nan"), 0.8], dtype=DTYPE)
    k = torch.as_tensor(brute_obs_matrix(mdp, p, normalized=False)).t()[o]  # [3, g]
    ref = base.log_prob(mdp, o) - 0.5 * ((c.log()[:, None] - k.log()) / 0.5) ** 2 \
        - math.log(0.5 * math.sqrt(2 * math.pi))
    got = ev.log_prob(mdp, o, c)
    torch.testing.assert_close(got[[0, 2]], ref[[0, 2]], rtol=0, atol=1e-12)
    torch.testing.assert_close(got[1], base.log_prob(mdp, o)[1], rtol=0, atol=0)  # no score
    torch.testing.assert_close(ev.log_prob(mdp, o), base.log_prob(mdp, o))
    with pytest.raises(MDPValidationError):
        ConfidenceEvidence(base, 0.0)
    with pytest.raises(MDPValidationError):
        ConfidenceEvidence(KnownObservation(np.eye(mdp.num_pairs)), 0.5)


def test_known_and_perfect_models():
    mdp = obs_mdp(seed=6)
    P = mdp.num_pairs
    rng = np.random.default_rng(0)
    Mx = rng.random((P, P)) + np.eye(P)
    Mx /= Mx.sum(1, keepdims=True)
    known = KnownObservation(Mx)
    o = torch.tensor([0, 2, 2])
    torch.testing.assert_close(known.log_prob(mdp, o), torch.as_tensor(np.log(Mx)).t()[o])
    torch.testing.assert_close(known.log_matrix(mdp), torch.as_tensor(np.log(Mx)))
    lp = Perfect().log_prob(mdp, o)
    assert torch.equal(lp.argmax(-1), o) and torch.isneginf(lp).sum() == 3 * (P - 1)
    assert torch.equal(Perfect().sample(mdp, o), o)
    with pytest.raises(MDPValidationError):
        KnownObservation(Mx[:-1, :-1]).log_prob(mdp, o)
    with pytest.raises(MDPValidationError):
        KnownObservation(Mx * 2)
    with pytest.raises(MDPValidationError):
        FeatureNoise(reliability=[0.5, 1.5, 0.5, 0.5]).log_prob(mdp, o)
    with pytest.raises(MDPValidationError):
        FeatureNoise(reliability=[0.9] * 4).log_prob(mdp, torch.tensor([P]))
