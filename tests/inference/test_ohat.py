"""Eq. 7 statistics and the sparse (o, g-hat) table against loops over steps."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
import torch

from rimeo_ppl.data import DataValidationError, NoisyTrajectory, observed_batch
from rimeo_ppl.inference.ohat import ConfidenceStats, ConstraintTable
from rimeo_ppl.mdp import TabularMDP


def mdp_and_sessions(seed=1, sessions=3):
    rng = np.random.default_rng(seed)
    S, A = 6, 3
    T = rng.dirichlet(np.ones(S), size=(S, A))
    mdp = TabularMDP(T, rng.random((S, A, 2)), np.ones(S) / S, 0.9,
                     obs_features=(rng.random((S, A, 3)) < 0.5).astype(float))
    P = mdp.num_pairs
    out = []
    for s in range(sessions):
        trajs = []
        for _ in range(2 + s):
            L = int(rng.integers(1, 5))
            o = rng.integers(P // 2, size=L)  # half of the pairs are never observed
            pr = mdp.valid_pairs[o]
            trajs.append(NoisyTrajectory(pr[:, 0], pr[:, 1], rng.uniform(0.1, 1.0, L)))
        out.append(trajs)
    return mdp, out


def test_o_hat_running_average_equals_batch_average_and_skips_missing_scores():
    mdp, sessions = mdp_and_sessions()
    stats = ConfidenceStats.empty(mdp.num_pairs)
    sums, counts = defaultdict(float), defaultdict(int)
    for trajs in sessions:
        batch = observed_batch(mdp, trajs)
        batch.confidence[0, 0] = float("nan")  # a step without a score
        stats = stats.update(batch)
        for n, tr in enumerate(trajs):
            for t, (s, a, c) in enumerate(zip(tr.states.tolist(), tr.actions.tolist(),
                                              tr.confidence.tolist())):
                if (n, t) == (0, 0):
                    continue
                o = int(mdp.pair_index[s, a])
                sums[o] += c
                counts[o] += 1
    o_hat = stats.o_hat()
    for o in range(mdp.num_pairs):
        if counts[o]:
            assert abs(float(o_hat[o]) - sums[o] / counts[o]) < 1e-14
            assert float(stats.counts[o]) == counts[o]
        else:
            assert not stats.observed[o] and float(o_hat[o]) == 0.0
    assert not stats.observed.all()
    assert float(stats.o_hat(fill=-1.0)[~stats.observed][0]) == -1.0


def test_constraint_table_equals_a_dense_count_table():
    """The sparse table is the dense [P, P] table of (o, g-hat) counts and confidence sums
    (the former representation), built here by loops."""
    mdp, sessions = mdp_and_sessions(seed=2, sessions=4)
    P = mdp.num_pairs
    rng = np.random.default_rng(3)
    table = ConstraintTable.empty(P)
    dense_n, dense_c = np.zeros((P, P)), np.zeros((P, P))
    for trajs in sessions:
        batch = observed_batch(mdp, trajs)
        g = torch.as_tensor(rng.integers(P, size=tuple(batch.pairs.shape)))
        table = table.add(batch, g)
        for n in range(batch.num_trajectories):
            for t in range(int(batch.lengths[n])):
                o = int(batch.pairs[n, t])
                dense_n[o, int(g[n, t])] += 1
                dense_c[o, int(g[n, t])] += float(batch.confidence[n, t])
    oi, gi = np.nonzero(dense_n)
    assert torch.equal(table.keys, torch.as_tensor(oi * P + gi))  # sorted, distinct
    assert torch.equal(table.observed, torch.as_tensor(oi))
    assert torch.equal(table.ground_truth, torch.as_tensor(gi))
    np.testing.assert_allclose(table.counts.numpy(), dense_n[oi, gi], rtol=0, atol=0)
    np.testing.assert_allclose(table.conf_sums.numpy(), dense_c[oi, gi], rtol=0, atol=1e-12)
    np.testing.assert_allclose(table.mean_confidence().numpy(), dense_c[oi, gi] / dense_n[oi, gi],
                               rtol=0, atol=1e-14)
    assert table.keys.numel() <= sum(int(observed_batch(mdp, t).mask.sum()) for t in sessions)


def test_bad_scores_are_named():
    mdp, sessions = mdp_and_sessions()
    batch = observed_batch(mdp, sessions[1])
    batch.confidence[1, 0] = 2.0
    with pytest.raises(DataValidationError, match=r"trajectories\[1\].confidence, step 0"):
        ConfidenceStats.empty(mdp.num_pairs).update(batch)
    with pytest.raises(DataValidationError, match="confidence"):
        ConstraintTable.empty(mdp.num_pairs).add(batch, batch.pairs)
