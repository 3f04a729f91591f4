"""What a converted problem tells a new user: its absorbing states (left out of LBA), the
noise it simulated (fractions of wrong steps and features, or a target fraction), the
policy shapes of the learners on it, and errors that name what was passed."""

from __future__ import annotations

import logging
import warnings

import pytest
import torch

from rimeo_ppl.data import NoisyTrajectory
from rimeo_ppl.errors import DataValidationError, MDPValidationError, RimeoWarning
from rimeo_ppl.interop import GYMNASIUM_IDS, SimulationInfo, from_gymnasium, from_seals
from rimeo_ppl.learners import RIMEO, make_learner
from rimeo_ppl.metrics import learned_behavior_accuracy, misperception

gym = pytest.importorskip("gymnasium")
warnings.filterwarnings("ignore", category=DeprecationWarning)


@pytest.fixture(scope="module")
def lake():
    return from_gymnasium(gym.make("FrozenLake-v1"), discount=0.95)


@pytest.fixture(scope="module")
def cliff():
    pytest.importorskip("seals")
    return from_seals(gym.make("seals/CliffWorld7x4-v0"))


def test_absorbing_states_are_the_holes_and_the_goal(lake):
    names = lake.mdp().state_names
    got = [names[s][-1] for s in lake.absorbing_states.nonzero().flatten().tolist()]
    assert got == ["H", "H", "H", "H", "G"]
    acc = learned_behavior_accuracy(lake.expert_policy(), lake.expert_policy(), lake)
    assert acc == 1.0 and acc.num_states == 11 and len(acc.excluded) == 5
    # a uniform policy: credit 1/4 in every state, absorbing ones excluded or not
    uniform = torch.full((16, 4), 0.25, dtype=torch.float64)
    assert learned_behavior_accuracy(uniform, lake.expert_policy(), lake) == 0.25


def test_simulate_reports_the_noise_it_drew(lake, caplog):
    with caplog.at_level(logging.INFO, logger="rimeo_ppl.problem"):
        noisy, truth, info = lake.simulate(6, 15, noise=0.1, seed=0, return_info=True)
    assert isinstance(info, SimulationInfo) and info.steps == 90
    m = misperception(lake.mdp(), noisy, truth)
    assert (info.wrong_steps, info.wrong_features) == (m.wrong_steps, m.wrong_features)
    assert 0 < info.wrong_features < info.wrong_steps < 1
    assert torch.equal(info.reliability, lake.true_reliability(0.1))
    assert "misperceived" in caplog.text and "0.1 per feature" in caplog.text
    # the same draws as without return_info
    again, truth2 = lake.simulate(6, 15, noise=0.1, seed=0)
    assert again == noisy and truth2 == truth


def test_simulate_targets_a_fraction_of_wrong_steps(lake):
    noisy, truth, info = lake.simulate(60, 20, wrong_steps=0.3, seed=1, return_info=True)
    assert lake.expected_wrong_steps(info.noise, truth) == pytest.approx(0.3, abs=1e-9)
    assert 0 < info.noise < 0.1
    assert info.wrong_steps == pytest.approx(0.3, abs=0.05)  # 1,200 steps drawn
    assert lake.expected_wrong_steps(0.0, truth) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(MDPValidationError, match="wrong_steps") as e:
        lake.simulate(2, 5, wrong_steps=0.99)
    assert e.value.value == 0.99
    with pytest.raises(MDPValidationError, match="not both"):
        lake.simulate(2, 5, noise=0.1, wrong_steps=0.2)


def test_simulate_past_a_finite_horizon_names_the_length(cliff):
    with pytest.raises(MDPValidationError, match="horizon 9") as e:
        cliff.simulate(2, 20)
    assert e.value.field == "length" and e.value.value == 20
    with pytest.raises(MDPValidationError, match="positive int"):
        cliff.simulate(2, 0)


def test_policy_shape_follows_the_mdp(lake, cliff):
    noisy, _ = lake.simulate(3, 8, seed=0)
    learner = RIMEO(lake.mdp(), seed=0)
    res = learner.session(noisy)
    assert res.policy.shape == learner.policy().shape == (16, 4)          # stationary
    assert learner.planning_policy().shape == (8, 16, 4)                  # demo horizon
    torch.testing.assert_close(learner.policy(), learner.planning_policy()[0])
    assert learned_behavior_accuracy(learner.policy(), lake.expert_policy(), lake) >= 0
    noisy, _ = cliff.simulate(3, 9, seed=0)
    for method in ("rimeo", "rimeo-ml", "mlirl"):
        learner = make_learner(method, cliff.mdp(), seed=0)
        res = learner.session(noisy)
        assert res.policy.shape == learner.policy().shape == (9, 28, 4), method
    assert cliff.expert_policy().shape == (9, 28, 4)
    learned_behavior_accuracy(res.policy, cliff.expert_policy(), cliff)


def test_perceived_demonstrations_are_asked_for_by_name(lake):
    noisy, truth = lake.simulate(2, 6, seed=0)
    with pytest.raises(DataValidationError, match="not a plain Trajectory") as e:
        RIMEO(lake.mdp()).session(truth)
    assert e.value.field == "trajectories[0]" and e.value.value == "Trajectory"
    unscored = [NoisyTrajectory(t.states, t.actions) for t in noisy]
    with pytest.warns(RimeoWarning, match="no confidence scores"):
        RIMEO(lake.mdp()).session(unscored)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RimeoWarning)
        make_learner("rimeo-ml", lake.mdp()).session(unscored)   # scores are optional
        RIMEO(lake.mdp()).session(noisy)


ALL_IDS = sorted({i for ids in GYMNASIUM_IDS.values() for i in ids})


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_every_documented_id_converts_where_installed(env_id):
    """The ids of gymnasium 0.29 and of 1.x: the one the installed version lacks is
    skipped, and refused by name."""
    from rimeo_ppl.interop import gymnasium_id

    spec = gym.registry.get(env_id)
    if spec is None:
        with pytest.raises(MDPValidationError, match=f"no environment '{env_id}'"):
            gymnasium_id(env_id)
        pytest.skip(f"gymnasium {gym.__version__} has no {env_id}")
    prob = from_gymnasium(env_id, discount=0.9)
    assert prob.name == env_id and gymnasium_id(env_id) == env_id
    assert gymnasium_id(env_id.rpartition("-v")[0]).rpartition("-v")[0] == \
        env_id.rpartition("-v")[0]
    noisy, truth = prob.simulate(2, 6, noise=0.05, seed=0)
    res = make_learner("rimeo-ml", prob.mdp(), seed=0, em_iterations=1).session(noisy)
    acc = learned_behavior_accuracy(res.policy, prob.expert_policy(), prob)
    assert res.policy.shape == (prob.mdp().num_states, prob.mdp().num_actions)
    assert 0 <= acc <= 1 and acc.num_states + len(acc.excluded) == prob.mdp().num_states


def test_make_kwargs_only_with_an_id():
    prob = from_gymnasium("FrozenLake", make_kwargs={"map_name": "8x8"})
    assert prob.mdp().num_states == 64
    with pytest.raises(MDPValidationError, match="make_kwargs"):
        from_gymnasium(gym.make("FrozenLake-v1"), make_kwargs={"map_name": "8x8"})


def test_what_a_new_user_passes_by_mistake_is_named(lake):
    import rimeo_ppl as rp

    with pytest.raises(MDPValidationError, match=r"TabularProblem's MDP is its \.mdp\(\)"):
        RIMEO(lake)
    with pytest.raises(MDPValidationError, match=r"call the method: \.mdp\(\)"):
        learned_behavior_accuracy(lake.expert_policy(), lake.expert_policy(), lake.mdp)
    with pytest.raises(MDPValidationError, match="module's MDP is its .mdp()") as e:
        import rimeo_ppl.domains.onion_sorting as onion
        rp.soft_policy(onion, torch.zeros(3))
    assert e.value.value == "rimeo_ppl.domains.onion_sorting"
    with pytest.raises(DataValidationError, match="pass noisy") as e:
        RIMEO(lake.mdp()).session(lake.simulate(2, 5, seed=0))   # the (noisy, truth) pair
    assert e.value.field == "trajectories[0]" and e.value.value == "list of 2"
