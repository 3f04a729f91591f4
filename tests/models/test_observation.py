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
from rimeo_ppl.models import observation as obs
from rimeo_ppl.models.observation import (
    ConfidenceEvidence,
    FeatureNoise,
    KnownObservation,
    Perfect,
    _distinct_vectors,
    _normalizer_by_axes,
    _normalizer_direct,
    _normalizer_sparse,
    log_normalizer,
    normalizer_plan,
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


# ---------------------------------------------------------------- the normalizer
def dense_log_z(psi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``log sum_o k(o, g)`` over the rows of ``psi [P, M]`` by enumerating every pair
    ``(o, g)`` in log space (``-inf`` where a factor is exactly 0), ``[B.., P]``."""
    agree = (psi[:, None, :] == psi[None, :, :])  # [o, g, M]
    with np.errstate(divide="ignore"):
        lp, lq = torch.log(p), torch.log1p(-p)
    pb = p.shape[:-1]
    lp, lq = lp.reshape(*pb, 1, 1, -1), lq.reshape(*pb, 1, 1, -1)
    logk = torch.where(agree, lp, lq)
    logk = torch.where(torch.isneginf(logk).any(-1, keepdim=True), float("-inf"), logk)
    return torch.logsumexp(logk.sum(-1), -2)


def dense_z(psi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``sum_o k(o, g)`` in probability space (differentiable at p in {0, 1})."""
    agree = (psi[:, None, :] == psi[None, :, :]).to(p.dtype)
    pe = p.reshape(*p.shape[:-1], 1, 1, -1)
    return (agree * pe + (1 - agree) * (1 - pe)).prod(-1).sum(-2)


def structured_features(rng, P: int, M: int, kind: str) -> torch.Tensor:
    """Random binary features with the structure the normalizer exploits."""
    x = rng.random((P, M)) < 0.5
    if kind == "code":  # an identity code over the pairs, random features on top
        bits = max(1, int(np.ceil(np.log2(P))))
        code = (np.arange(P)[:, None] >> np.arange(bits)) & 1
        x[:, :min(bits, M)] = code[:, :M]
    elif kind == "const" and M > 1:
        x[:, 0] = True
        x[:, M - 1] = False
    elif kind == "dup" and M > 2:
        x[:, 1] = x[:, 0]
        x[:, 2] = ~x[:, 0]  # a complement: the same agreement
    elif kind == "onehot" and M > 2:
        k = rng.integers(3, size=P)
        x[:, :3] = np.arange(3) == k[:, None]
    return torch.as_tensor(x, dtype=DTYPE)


def reliabilities(rng, M: int, edge: str, batch: int) -> torch.Tensor:
    p = rng.uniform(0.05, 0.95, size=(batch, M))
    if edge == "ones":
        p[:, 0] = 1.0
    elif edge == "zeros":
        p[:, -1] = 0.0
    elif edge == "near":
        p[:, 0], p[:, -1] = 1 - 1e-9, 1e-9
    elif edge == "tiny":  # duplicated features at 1e-200: Z underflows, the log paths run
        p[:, :] = 1e-200
    t = torch.as_tensor(p)
    return t[0] if batch == 1 else t


def assert_log_z_close(got, ref, tol=1e-10):
    """``log Z`` agrees to ``tol`` (relative on Z); ``Z = 0`` reads as below -1e29."""
    zero = torch.isneginf(ref)
    assert bool((got[zero] < -1e29).all())
    assert torch.isfinite(got).all()
    if bool((~zero).any()):
        err = float((got[~zero] - ref[~zero]).abs().max())
        assert err <= tol, err


@settings(max_examples=60, deadline=None)
@given(P=st.integers(1, 24), M=st.integers(1, 7), seed=st.integers(0, 10**6),
       kind=st.sampled_from(["random", "code", "const", "dup", "onehot"]),
       edge=st.sampled_from(["interior", "ones", "zeros", "near", "tiny"]),
       batch=st.sampled_from([1, 3]))
def test_every_normalizer_method_equals_the_dense_sum(P, M, seed, kind, edge, batch):
    """The axis-by-axis, sparse (any axis order) and direct normalizers, and the automatic
    choice on reduced features, against enumeration of every (o, g) in log space:
    identity codes, constant, duplicated and one-hot features, reliabilities at and near 0
    and 1, batched reliabilities, and underflow (the log-space paths)."""
    rng = np.random.default_rng(seed)
    psi = structured_features(rng, P, M, kind)
    if edge == "tiny" and M > 1:
        psi[:, 1] = psi[:, 0]
    p = reliabilities(rng, M, edge, batch)
    ref = dense_log_z(psi, p)
    uniq, inv, cnt = torch.unique(psi, dim=0, return_inverse=True, return_counts=True)
    log_c = cnt.to(DTYPE).log()
    order = tuple(int(j) for j in rng.permutation(M))
    for got in (_normalizer_by_axes(uniq, log_c, p), _normalizer_direct(uniq, log_c, p),
                _normalizer_sparse(uniq, log_c, p), _normalizer_sparse(uniq, log_c, p, order)):
        assert_log_z_close(got[..., inv], ref)
    for method in ("axes", "sparse", "direct"):
        with forced(method):
            assert_log_z_close(log_normalizer(psi.clone(), p), ref)


def test_underflowing_normalizers_take_their_log_space_paths():
    """Every Z near 1e-288: each method's log-space path (and the direct sum's logsumexp
    fallback) is exact."""
    psi = torch.tensor([[0.0] * 20, [1.0] * 20, [1.0] * 20], dtype=DTYPE)
    p = torch.tensor([1e-200] * 2 + [1 - 2**-53] * 18, dtype=DTYPE)
    ref = dense_log_z(psi, p)  # self terms 1e-400, cross terms (1.1e-16)^18 ~ 1e-288
    assert -700 < float(ref.min()) and float(ref.max()) < -600
    uniq, inv, cnt = torch.unique(psi, dim=0, return_inverse=True, return_counts=True)
    for fn in (_normalizer_by_axes, _normalizer_direct, _normalizer_sparse):
        assert_log_z_close(fn(uniq, cnt.to(DTYPE).log(), p)[inv], ref, tol=1e-12)
    for method in ("axes", "sparse", "direct"):
        with forced(method):
            assert_log_z_close(log_normalizer(psi.clone(), p), ref, tol=1e-12)


class forced:
    """Every exact plan takes ``method`` (where it applies)."""

    def __init__(self, method):
        self.method = method

    def __enter__(self):
        obs._FORCE = self.method

    def __exit__(self, *exc):
        obs._FORCE = None


@settings(max_examples=25, deadline=None)
@given(P=st.integers(2, 16), M=st.integers(1, 6), seed=st.integers(0, 10**6),
       kind=st.sampled_from(["random", "code", "dup", "const", "onehot"]),
       edge=st.sampled_from(["interior", "near", "ones"]))
def test_normalizer_gradients_equal_the_dense_forms(P, M, seed, kind, edge):
    """d/dp of sum_g w(g) log Z(g) by autograd through each method equals the dense
    form's, to 1e-10 (at p = 1 exactly: the probability-space methods; the direct sum's
    log-space kernel carries rounding at the scale of its d log p / dp = 1 / p)."""
    rng = np.random.default_rng(seed)
    psi = structured_features(rng, P, M, kind)
    p0 = reliabilities(rng, M, edge, 1)
    w = torch.as_tensor(rng.random(P))
    q = p0.clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad(w @ dense_z(psi, q).log(), q)
    methods = ("axes", "sparse") if edge == "ones" else ("axes", "sparse", "direct")
    for method in methods:
        with forced(method):
            q = p0.clone().requires_grad_(True)
            (g,) = torch.autograd.grad(w @ log_normalizer(psi.clone(), q), q)
        scale = float(1 / torch.minimum(p0, 1 - p0).min()) if method == "direct" else 1.0
        torch.testing.assert_close(g, g_ref, rtol=1e-10,
                                   atol=1e-10 * float(w.sum()) * scale)


def test_normalizer_gradcheck_each_method():
    rng = np.random.default_rng(3)
    psi = structured_features(rng, 12, 5, "dup")
    p = torch.as_tensor(rng.uniform(0.2, 0.9, 5)).requires_grad_(True)
    for method in ("axes", "sparse", "direct"):
        with forced(method):
            assert torch.autograd.gradcheck(lambda q: log_normalizer(psi, q), (p,))


def test_normalizer_plan_by_cost_and_memory_not_a_cube_cap():
    """An identity code at M = 23 (P = 131,044) takes the cube (8M cells), not the O(U^2)
    direct sum; constant and duplicated features do not count; many features that are
    functions of a few (one-hot, flags) take the sparse transform."""
    rng = np.random.default_rng(0)
    P = 131_044
    code = (np.arange(P)[:, None] >> np.arange(17)) & 1
    psi = torch.as_tensor(np.concatenate([rng.random((P, 6)) < 0.5, code], 1), dtype=DTYPE)
    p = torch.full((23,), 0.9, dtype=DTYPE)
    plan = normalizer_plan(psi, p)
    assert plan.method == "axes" and plan.fits and plan.seconds < 10
    assert plan.bytes < 2**30
    # the same with 4 constant features and 6 copies: still 23 axes
    extra = torch.cat([psi, torch.ones(P, 2, dtype=DTYPE), torch.zeros(P, 2, dtype=DTYPE),
                       psi[:, :3], 1 - psi[:, 3:6]], 1)
    plan2 = normalizer_plan(extra, torch.full((33,), 0.9, dtype=DTYPE))
    assert plan2.method == "axes" and plan2.seconds == pytest.approx(plan.seconds)
    # one-hot blocks: 24 features, 4096 vectors; the cube would be 2^24 x 24 cell steps
    k = rng.integers(4, size=(4096, 6))
    onehot = torch.as_tensor((k[:, :, None] == np.arange(4)).reshape(4096, 24), dtype=DTYPE)
    plan3 = normalizer_plan(onehot, torch.full((24,), 0.8, dtype=DTYPE))
    assert plan3.method in ("sparse", "direct") and plan3.fits
    ref = dense_log_z(onehot[:300], torch.full((24,), 0.8, dtype=DTYPE))
    uniq, inv, cnt = _distinct_vectors(onehot[:300])
    with forced("sparse"):
        assert_log_z_close(log_normalizer(onehot[:300], torch.full((24,), 0.8,
                                                                   dtype=DTYPE)), ref)


def test_beyond_the_limits_a_clear_error_or_the_bounded_approximation(monkeypatch):
    """No exact method within the limits: an error naming the approximation and its bound,
    decided before any work; with approx allowed, within the documented bound."""
    rng = np.random.default_rng(1)
    P, M = 40, 9
    psi = torch.as_tensor(rng.random((P, M)) < 0.5, dtype=DTYPE)
    p = torch.as_tensor(rng.uniform(0.55, 0.99, M))
    p[2] = 0.5  # uninformative: dropped first, at no error
    monkeypatch.setattr(obs, "NORMALIZER_SECONDS", 1e-5)
    with pytest.raises(MDPValidationError, match="normalizer='approx'.*nats"):
        log_normalizer(psi, p)
    with pytest.raises(MDPValidationError, match="approx"):
        FeatureNoise(psi, p).log_normalizer(obs_mdp_for(psi))
    plan = normalizer_plan(psi, p, approx=True)
    assert 2 in plan.dropped and plan.fits
    logit = (p.log() - (-p).log1p()).abs()
    assert plan.error_bound == pytest.approx(0.5 * float(logit[list(plan.dropped)].sum()))
    got = log_normalizer(psi, p, approx=True)
    err = (got - dense_log_z(psi, p)).abs().max()
    assert float(err) <= plan.error_bound + 1e-12
    model = FeatureNoise(psi, p, normalizer="approx")
    torch.testing.assert_close(model.log_normalizer(obs_mdp_for(psi)), got)
    with pytest.raises(MDPValidationError):
        FeatureNoise(psi, p, normalizer="fast")


def obs_mdp_for(psi: torch.Tensor) -> TabularMDP:
    """A one-action MDP whose valid pairs carry the rows of ``psi``."""
    P = psi.shape[0]
    T = np.full((P, 1, P), 1.0 / P)
    return TabularMDP(T, np.zeros((P, 1, 1)), np.ones(P) / P, 0.9,
                      obs_features=psi.numpy()[:, None, :])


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
