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


@pytest.mark.parametrize("name, evaluation, hooks", [
    ("onion_sorting", "sorting", ()), ("perimeter_patrol", "breach", ("figures",))])
def test_each_domain_is_a_tabular_problem(name, evaluation, hooks):
    """A paper domain is a TabularProblem: the module's functions are its methods, its
    hooks resolve to the domain's functions, and it pickles by value."""
    import importlib
    import pickle

    from rimeo_ppl import TabularProblem, optimal_policy

    dom = importlib.import_module(f"rimeo_ppl.domains.{name}")
    recorded = importlib.import_module(f"rimeo_ppl.domains.{name}.recorded")
    sim = importlib.import_module(f"rimeo_ppl.domains.{name}.sim")
    prob = dom.problem()
    assert isinstance(prob, TabularProblem) and prob is dom.problem()
    assert prob.mdp() is dom.mdp()
    assert torch.equal(dom.expert_policy(), optimal_policy(dom.mdp(), dom.true_theta()))
    assert torch.equal(prob.true_reliability(), dom.true_reliability(0.3))
    noisy, truth = prob.simulate(2, 3, seed=torch.Generator().manual_seed(5))
    assert (noisy, truth) == dom.simulate(2, 3, 0.3, torch.Generator().manual_seed(5))
    assert prob.hook(f"evaluate:{evaluation}") is getattr(sim, f"evaluate_{evaluation}")
    for hook in hooks:  # e.g. the figure hook of plot_dir
        assert getattr(dom, hook) is getattr(prob, hook)
    assert dom.recorded_sessions is prob.recorded_sessions is recorded.recorded_sessions
    assert not prob.absorbing_states.any()  # LBA scores every state, as with the MDP
    again = pickle.loads(pickle.dumps(prob))
    assert again.simulate(2, 3, seed=1) == prob.simulate(2, 3, seed=1)
