"""The pair-HMM: factored sparse transitions against the dense pair-to-pair chain."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rimeo_ppl.data import ObservedBatch, Trajectory, observed_batch
from rimeo_ppl.mdp import MDPValidationError, TabularMDP
from rimeo_ppl.models.observation import FeatureNoise, KnownObservation
from rimeo_ppl.models.pair_hmm import emission_log_probs, pair_hmm
from rimeo_ppl.planning import soft_policy


def sparse_mdp(S=30, A=3, seed=0, horizon=None, dense=False, branching=2):
    rng = np.random.default_rng(seed)
    allowed = rng.random((S, A)) < 0.7
    allowed[:, 0] = True
    idx, vals = [], []
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            if allowed[s, a]:
                nxt = rng.choice(S, size=branching, replace=False)
                w = rng.dirichlet(np.ones(branching))
                T[s, a, nxt] = w
                for n_, v in zip(nxt, w):
                    idx.append((s, a, n_))
                    vals.append(v)
    trans = T if dense else torch.sparse_coo_tensor(torch.tensor(idx).t(), vals, (S, A, S))
    psi = (rng.random((S, A, 3)) < 0.5).astype(float)
    return TabularMDP(trans, rng.normal(size=(S, A, 2)), rng.dirichlet(np.ones(S)), 0.9,
                      horizon, obs_features=psi, allowed=allowed), T


@pytest.mark.parametrize("dense,branching", [(False, 2), (True, 2), (True, 30)])
@pytest.mark.parametrize("horizon", [None, 4])
def test_factored_chain_equals_dense_pair_chain(dense, branching, horizon):
    """Sparse (CSR) or dense storage of T over the valid pairs, chosen by its density."""
    mdp, T = sparse_mdp(dense=dense, horizon=horizon, branching=branching)
    pi = soft_policy(mdp, torch.tensor([1.0, -2.0], dtype=torch.float64))
    hmm = pair_hmm(mdp, pi, FeatureNoise(reliability=[0.9, 0.8, 0.7]))
    assert hmm.transitions.sparse == (branching == 2)
    vp = mdp.valid_pairs.numpy()
    P = len(vp)
    Tpp = T[vp[:, 0], vp[:, 1]][:, vp[:, 0]]  # [P, P]: T(s_q | p)
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.random((P, 5)))
    torch.testing.assert_close(hmm.transitions.push(x), torch.as_tensor(Tpp.T @ x.numpy()),
                               rtol=0, atol=1e-12)
    torch.testing.assert_close(hmm.transitions.pull(x), torch.as_tensor(Tpp @ x.numpy()),
                               rtol=0, atol=1e-12)
    log_init, log_trans = hmm.dense(4)
    pol = pi if pi.dim() == 3 else pi.expand(4, -1, -1)
    ref_init = np.log(mdp.initial.numpy()[vp[:, 0]] * pol[0].numpy()[vp[:, 0], vp[:, 1]])
    np.testing.assert_allclose(log_init.numpy(), ref_init, rtol=0, atol=1e-12)
    with np.errstate(divide="ignore"):
        for t in range(3):
            ref = np.log(Tpp * pol[t + 1].numpy()[vp[:, 0], vp[:, 1]][None, :])
            np.testing.assert_array_equal(np.isfinite(log_trans[t].numpy()), np.isfinite(ref))
            fin = np.isfinite(ref)
            np.testing.assert_allclose(log_trans[t].numpy()[fin], ref[fin], atol=1e-12)
    # the predecessor lists are T^T, for either storage
    crow, col, val = hmm.transitions.predecessors()
    for s2 in (0, 7, 29):
        preds = np.sort(col[crow[s2]:crow[s2 + 1]].numpy())
        np.testing.assert_array_equal(preds, np.nonzero(T[vp[:, 0], vp[:, 1], s2] > 0)[0])


def test_emissions_are_per_step_and_zero_on_padding():
    mdp, _ = sparse_mdp(S=6)
    pi = soft_policy(mdp, torch.zeros(2, dtype=torch.float64))
    model = FeatureNoise(reliability=[0.9, 0.8, 0.7])
    hmm = pair_hmm(mdp, pi, model)
    vp = mdp.valid_pairs
    batch = observed_batch(mdp, [Trajectory(vp[[0, 3, 1], 0], vp[[0, 3, 1], 1]),
                                 Trajectory(vp[[2], 0], vp[[2], 1])])
    E = emission_log_probs(hmm, batch)  # [T, P, N]
    assert E.shape == (3, mdp.num_pairs, 2)
    torch.testing.assert_close(E[1, :, 0], model.log_prob(mdp, torch.tensor(3)))
    assert torch.all(E[1:, :, 1] == 0)
    assert isinstance(batch, ObservedBatch) and torch.isnan(batch.confidence).all()


def test_bad_policy_and_model():
    mdp, _ = sparse_mdp(S=6)
    with pytest.raises(MDPValidationError, match="policy"):
        pair_hmm(mdp, torch.zeros(3, 3), FeatureNoise(reliability=[0.9] * 3))
    pi = soft_policy(mdp, torch.zeros(2, dtype=torch.float64))
    with pytest.raises(MDPValidationError, match="policy"):
        pair_hmm(mdp, -pi, FeatureNoise(reliability=[0.9] * 3))
    with pytest.raises(MDPValidationError, match="obs_model"):
        pair_hmm(mdp, pi, "noise")
    P = mdp.num_pairs
    hmm = pair_hmm(mdp, pi, KnownObservation(np.eye(P + 1)))
    batch = observed_batch(mdp, [Trajectory(mdp.valid_pairs[:2, 0], mdp.valid_pairs[:2, 1])])
    with pytest.raises(MDPValidationError, match="matrix"):
        emission_log_probs(hmm, batch)
