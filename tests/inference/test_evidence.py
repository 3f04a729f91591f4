"""log_evidence against brute-force enumeration over the ground-truth sequences."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from conftest import make_random_mdp

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.inference.evidence import log_evidence
from rimeo_ppl.mdp import MDPValidationError
from rimeo_ppl.models.families import AsymmetricFeatureNoise, PairConfusion
from rimeo_ppl.models.observation import Perfect, pair_obs_features
from rimeo_ppl.planning import soft_policy

D = torch.float64


def test_log_evidence_is_the_enumerated_likelihood_per_step():
    mdp = make_random_mdp(3, 2, 2, horizon=3, seed=7, M=2, disallow=0.0)
    model = PairConfusion(AsymmetricFeatureNoise(pair_obs_features(mdp), [0.9, 0.7],
                                                 [0.05, 0.2]))
    policy = soft_policy(mdp, torch.tensor([0.3, -1.0], dtype=D))  # [H, S, A]
    vp = mdp.valid_pairs
    rng = np.random.default_rng(0)
    data = [rng.integers(0, mdp.num_pairs, L) for L in (3, 1, 2)]
    trajs = [NoisyTrajectory(vp[torch.as_tensor(p), 0], vp[torch.as_tensor(p), 1],
                             torch.full((len(p),), 0.5, dtype=D)) for p in data]
    O = model.log_matrix(mdp).exp().numpy()  # [g, o]
    T, p0, pol = mdp.transitions.numpy(), mdp.initial.numpy(), policy.numpy()
    total = 0.0
    for obs in data:
        lik = 0.0
        for seq in itertools.product(range(len(vp)), repeat=len(obs)):
            s, a = vp[seq[0]].tolist()
            pr = p0[s] * pol[0, s, a] * O[seq[0], obs[0]]
            for t in range(1, len(obs)):
                s2, a2 = vp[seq[t]].tolist()
                pr *= T[s, a, s2] * pol[t, s2, a2] * O[seq[t], obs[t]]
                s, a = s2, a2
            lik += pr
        total += math.log(lik)
    got = log_evidence(mdp, policy, model, trajs)
    assert float(got) == pytest.approx(total / 6, abs=1e-12)
    # a trajectory impossible under the model: -inf, not an error or NaN
    det = make_random_mdp(3, 2, 2, horizon=3, seed=7, M=2, disallow=0.0, deterministic=True)
    s0, a0 = 0, 0
    s1 = int(det.transitions[s0, a0].argmin())  # never reached from (s0, a0)
    assert float(det.transitions[s0, a0, s1]) == 0.0
    impossible = [Trajectory(torch.tensor([s0, s1]), torch.tensor([a0, 0]))]
    policy = soft_policy(det, torch.zeros(2, dtype=D))
    assert float(log_evidence(det, policy, Perfect(), impossible)) == -math.inf
    possible = [Trajectory(torch.tensor([s0, int(det.transitions[s0, a0].argmax())]),
                           torch.tensor([a0, 0]))]
    assert math.isfinite(float(log_evidence(det, policy, Perfect(), possible)))
    with pytest.raises(MDPValidationError):
        log_evidence("mdp", policy, model, trajs)
