"""Tests for domains/common.py: the domains' Eq. 6 kernel and identifiability check (the
observation sampler: tests/models/test_perception.py; reliability vectors:
tests/test_problem.py)."""

import pytest
import torch
from eq6_reference import brute_obs_matrix

from rimeo_ppl import MDPValidationError
from rimeo_ppl.domains import onion_sorting
from rimeo_ppl.domains.common import check_identifiable
from rimeo_ppl.models.observation import FeatureNoise


def test_simulation_uses_the_library_feature_noise_model():
    m = onion_sorting.mdp()
    p = onion_sorting.true_reliability({"BlemishedOnion": 0.3, "HandAtEye": 0.2,
                                        "OnionToBin": 0.1})
    lib = FeatureNoise(reliability=p).log_matrix(m).exp()
    brute = torch.as_tensor(brute_obs_matrix(m, p, normalized=False))
    torch.testing.assert_close(lib, brute / brute.sum(-1, keepdim=True))


def test_check_identifiable_detects_shared_feature_vectors():
    from rimeo_ppl import TabularMDP

    T = torch.full((2, 2, 2), 0.5, dtype=torch.float64)
    phi = torch.zeros(2, 2, 1)
    psi = torch.tensor([[[0.0], [1.0]], [[1.0], [0.0]]])
    twin = TabularMDP(T, phi, [0.5, 0.5], 0.9, obs_features=psi)
    with pytest.raises(MDPValidationError, match="share an observation feature"):
        check_identifiable(twin)
    check_identifiable(onion_sorting.mdp())
