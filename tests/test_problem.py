"""The core problem type (rimeo_ppl.problem): reliability vectors, the expert under theta or
the reward, hooks, labelled calibration data on seeds disjoint from the runs, errors."""

from __future__ import annotations

import pickle

import pytest
import torch

from rimeo_ppl import MDPValidationError, TabularMDP, TabularProblem, optimal_policy
from rimeo_ppl.metrics import misperception
from rimeo_ppl.problem import (
    LABELLED_SEED_BASE,
    MAX_RUN_SEED,
    labelled_seed,
    reliability_vector,
    session_seed,
)


def _chain(horizon=None) -> TabularMDP:
    """4 states on a ring, 2 actions (stay, step), one-hot state features, binary psi."""
    S, A = 4, 2
    T = torch.zeros(S, A, S, dtype=torch.float64)
    for s in range(S):
        T[s, 0, s] = 1.0
        T[s, 1, (s + 1) % S] = 0.9
        T[s, 1, s] = 0.1
    phi = torch.eye(S, dtype=torch.float64)[:, None, :].expand(S, A, S).clone()
    bits = torch.tensor([[0, 0], [1, 0], [0, 1], [1, 1]], dtype=torch.float64)
    psi = torch.cat([bits[:, None, :].expand(S, A, 2),
                     torch.eye(A, dtype=torch.float64)[None].expand(S, A, A)], -1)
    return TabularMDP(T, phi, torch.full((S,), 0.25, dtype=torch.float64), 0.9, horizon,
                      obs_features=psi, obs_feature_names=["b0", "b1", "stay", "step"])


THETA = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)


def test_reliability_vector_and_errors():
    names = ["x", "y", "z"]
    torch.testing.assert_close(reliability_vector(names, ["x", "z"], 0.25),
                               torch.tensor([0.75, 1.0, 0.75], dtype=torch.float64))
    torch.testing.assert_close(reliability_vector(names, ["x"], {"y": 0.5}),
                               torch.tensor([1.0, 0.5, 1.0], dtype=torch.float64))
    with pytest.raises(MDPValidationError, match="unknown observation feature"):
        reliability_vector(names, ["x"], {"w": 0.1})
    with pytest.raises(MDPValidationError, match="flip probability"):
        reliability_vector(names, ["x"], 1.5)
    with pytest.raises(MDPValidationError, match="float or a dict"):
        reliability_vector(names, ["x"], "lots")


def test_a_problem_of_theta_plans_its_expert_under_theta():
    m = _chain()
    prob = TabularProblem("chain", m, theta=THETA, noisy_features=["b0", "b1"], noise=0.3)
    assert torch.equal(prob.expert_policy(), optimal_policy(m, THETA))
    torch.testing.assert_close(prob.reward, m.reward_features @ THETA)
    assert torch.equal(prob.true_reliability(),
                       torch.tensor([0.7, 0.7, 1.0, 1.0], dtype=torch.float64))
    # copies: a caller's edit does not reach the problem
    prob.expert_policy().zero_()
    prob.true_theta().zero_()
    assert torch.equal(prob.expert_policy(), optimal_policy(m, THETA))
    assert torch.equal(prob.true_theta(), THETA)
    again = pickle.loads(pickle.dumps(prob))
    assert torch.equal(again.expert_policy(), prob.expert_policy())
    assert again.simulate(2, 4, seed=3) == prob.simulate(2, 4, seed=3)


def test_constructor_errors_name_the_field():
    m = _chain()
    with pytest.raises(MDPValidationError, match="reward") as e:
        TabularProblem("x", m)
    assert e.value.field == "reward"
    with pytest.raises(MDPValidationError, match="theta"):
        TabularProblem("x", m, theta=torch.ones(3))
    with pytest.raises(MDPValidationError, match="noisy_features"):
        TabularProblem("x", m, theta=THETA, noisy_features=["nope"])
    with pytest.raises(MDPValidationError, match="flip probability"):
        TabularProblem("x", m, theta=THETA, noise=2.0)
    with pytest.raises(MDPValidationError, match="unknown hook"):
        TabularProblem("x", m, theta=THETA, hooks={"plots": print})
    with pytest.raises(MDPValidationError, match="module:attribute"):
        TabularProblem("x", m, theta=THETA, hooks={"figures": 3})


def _figures(arrays, out, name=""):
    return [name]


def test_hooks_resolve_by_reference_and_as_attributes():
    prob = TabularProblem("x", _chain(), theta=THETA, hooks={
        "figures": f"{__name__}:_figures", "evaluate:count": len})
    assert prob.hook("figures") is _figures and prob.figures is _figures
    assert prob.hook("evaluate:count") is len
    assert prob.hook("recorded_sessions") is None
    assert not hasattr(prob, "recorded_sessions") and not hasattr(prob, "nothing")
    assert pickle.loads(pickle.dumps(prob)).figures is _figures


def _torch_stream(seed: int) -> list[float]:
    return torch.rand(4, generator=torch.Generator().manual_seed(seed)).tolist()


def test_labelled_seeds_are_disjoint_from_the_runs():
    runs = range(0, 2000)
    # torch reads the low 32 bits: compare them with the runs' session seeds
    sessions = {session_seed(s) % 2**32 for s in runs}
    assert sessions.isdisjoint({labelled_seed(s) % 2**32 for s in runs})
    # the argument in labelled_seed's docstring, at the top of the range
    top = [MAX_RUN_SEED - 1 - k for k in range(50)]
    assert {session_seed(s) % 2**32 for s in top}.isdisjoint(
        {labelled_seed(s) % 2**32 for s in range(50)})
    assert _torch_stream(labelled_seed(0)) != _torch_stream(session_seed(0))
    assert _torch_stream(2**32 + 5) == _torch_stream(5)  # why the low bits matter
    # recordings: above every run's recording seed (s + 100_003 k, k < 200)
    assert min(labelled_seed(s) for s in runs) >= LABELLED_SEED_BASE > \
        MAX_RUN_SEED + 100_003 * 200
    assert len({labelled_seed(s) for s in runs}) == len(runs)
    for bad in (-1, MAX_RUN_SEED, 1.5, True, "0"):
        with pytest.raises(MDPValidationError, match="seed"):
            labelled_seed(bad)


def test_labelled_is_simulate_on_the_labelled_seed():
    prob = TabularProblem("x", _chain(), theta=THETA, noise=0.2)
    noisy, truth = prob.labelled(5, 7)
    assert len(noisy) == len(truth) == 5
    assert [len(t) for t in noisy] == [len(t) for t in truth] == [10] * 5
    assert misperception(prob.mdp(), noisy, truth).steps == 50  # step by step
    assert (noisy, truth) == prob.simulate(5, 10, 0.2, labelled_seed(7))
    assert (noisy, truth) != prob.simulate(5, 10, 0.2, session_seed(7))
    n3, t3 = prob.labelled(2, 7, length=3, noise=0.4)
    assert (n3, t3) == prob.simulate(2, 3, 0.4, labelled_seed(7))
    # a finite horizon caps the default length
    short = TabularProblem("h", _chain(horizon=4), theta=THETA)
    assert [len(t) for t in short.labelled(2, 0)[1]] == [4, 4]


def test_labelled_errors():
    prob = TabularProblem("x", _chain(), theta=THETA)
    for count in (0, -1, 2.0, True):
        with pytest.raises(MDPValidationError, match="count"):
            prob.labelled(count, 0)
    with pytest.raises(MDPValidationError, match="seed"):
        prob.labelled(2, -3)
    with pytest.raises(MDPValidationError, match="no labelled recording"):
        prob.labelled(2, 0, data="recorded")
    with pytest.raises(MDPValidationError, match="'sim' or 'recorded'"):
        prob.labelled(2, 0, data="real")
    with pytest.raises(MDPValidationError, match="length"):
        TabularProblem("h", _chain(horizon=4), theta=THETA).labelled(2, 0, length=5)


def test_labelled_recorded_calls_the_hook_with_the_labelled_seed():
    calls = []

    def hook(count, seed, **kw):
        calls.append((count, seed, kw))
        return [], []

    prob = TabularProblem("x", _chain(), theta=THETA, hooks={"recorded_labelled": hook})
    prob.labelled(3, 2, data="recorded")
    prob.labelled(3, 2, data="recorded", length=4)
    assert calls == [(3, labelled_seed(2), {}), (3, labelled_seed(2), {"length": 4})]
