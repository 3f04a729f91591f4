"""Converters against the real packages: gymnasium toy text, seals tabular models, imitation
trajectories (skipped where a package is not installed; .ci/run installs all three)."""

from __future__ import annotations

import importlib.util
import warnings

import numpy as np
import pytest
import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.extras import MissingExtraError
from rimeo_ppl.interop import (
    TabularProblem,
    binary_codes,
    from_gymnasium,
    from_imitation,
    from_seals,
    to_imitation,
)
from rimeo_ppl.mdp import MDPValidationError

gym = pytest.importorskip("gymnasium")
warnings.filterwarnings("ignore", category=DeprecationWarning)


def make(name: str, **kwargs):
    """The newest registered version of a toy-text environment (gymnasium 0.29 and 1.x)."""
    ids = sorted(k for k in gym.registry if k.startswith(f"{name}-v"))
    return gym.make(ids[-1], **kwargs)


def reference_table(env) -> tuple[np.ndarray, np.ndarray, set]:
    """``T``, expected ``r`` and the terminal next states, read from ``P`` by loops."""
    base = env.unwrapped
    S, A = base.observation_space.n, base.action_space.n
    T, r, done = np.zeros((S, A, S)), np.zeros((S, A)), set()
    for s in range(S):
        for a in range(A):
            for p, s2, rew, term in base.P[s][a]:
                T[s, a, s2] += p
                r[s, a] += p * rew
                if term:
                    done.add(s2)
    return T, r, done


@pytest.mark.parametrize("name,kwargs", [("FrozenLake", {"map_name": "8x8"}),
                                         ("FrozenLake", {"is_slippery": False}),
                                         ("CliffWalking", {}), ("Taxi", {})])
def test_from_gymnasium_matches_the_transition_table(name, kwargs):
    env = make(name, **kwargs)
    prob = from_gymnasium(env, discount=0.9)
    m = prob.mdp()
    T_ref, r_ref, done = reference_table(env)
    T = m.dense_transitions().numpy()
    keep = np.array([s not in done for s in range(T.shape[0])])
    np.testing.assert_allclose(T[keep], T_ref[keep], atol=1e-12)
    np.testing.assert_allclose(prob.reward.numpy()[keep], r_ref[keep], atol=1e-12)
    for s in done:  # absorbing: every action stays, no reward
        assert (T[s, :, s] == 1).all() and (prob.reward[s] == 0).all()
    np.testing.assert_allclose(m.initial.numpy(), env.unwrapped.initial_state_distrib)
    assert m.discount == 0.9 and m.horizon is None
    assert m.obs_features.shape[2] == binary_codes(m.num_states).shape[1] + m.num_actions


def test_from_gymnasium_agrees_with_stepping_the_environment():
    """Deterministic FrozenLake and Taxi: env.step from a set state lands where T says."""
    for env in (make("FrozenLake", is_slippery=False), make("Taxi")):
        m = from_gymnasium(env, terminal="ignore").mdp()
        T = m.dense_transitions()
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        for s, a in zip(rng.integers(m.num_states, size=40), rng.integers(m.num_actions,
                                                                          size=40)):
            env.unwrapped.s = int(s)
            s2 = env.step(int(a))[0]
            assert T[s, a, s2] == 1.0, (s, a, s2)


def test_frozenlake_names_expert_and_simulated_perception():
    prob = from_gymnasium(make("FrozenLake", map_name="8x8", is_slippery=False),
                          noisy_features=[f"state_bit{j}" for j in range(6)])
    m = prob.mdp()
    assert m.state_names[0] == "0,0:S" and m.state_names[63] == "7,7:G"
    assert m.action_names == ["Left", "Down", "Right", "Up"]
    # the expert walks from S to G in 14 steps without falling into a hole
    truth = m.rollout(prob.expert_policy(), 1, 15, seed=torch.Generator().manual_seed(0))
    cells = [m.state_names[s] for s in truth[0].states.tolist()]
    assert cells[14] == "7,7:G" and not any(c.endswith(":H") for c in cells)
    # the perception flips state bits only; confidences are the Eq. 6 kernel values
    p = prob.true_reliability(0.1)
    assert p.tolist() == [0.9] * 6 + [1.0] * 4
    g1, g2 = (torch.Generator().manual_seed(3) for _ in range(2))
    noisy, truth = prob.simulate(5, 12, 0.1, g1)
    again, _ = prob.simulate(5, 12, 0.1, g2)
    assert noisy == again and all(isinstance(t, NoisyTrajectory) for t in noisy)
    for obs, tr in zip(noisy, truth):
        assert torch.equal(obs.actions, tr.actions)  # action features are noise-free
        flips = (binary_codes(64)[obs.states] != binary_codes(64)[tr.states]).sum(-1).double()
        np.testing.assert_allclose(obs.confidence, 0.9 ** (6 - flips) * 0.1 ** flips)


def test_reward_and_observation_feature_choices():
    env = make("FrozenLake", is_slippery=False)
    p = from_gymnasium(env, reward_features="reward", obs_features="onehot")
    m = p.mdp()
    assert m.num_reward_features == 1 and p.true_theta().tolist() == [1.0]
    assert m.obs_features.shape == (16, 4, 16 + 4)
    p = from_gymnasium(env, reward_features="state_action")
    torch.testing.assert_close(p.mdp().rewards(p.true_theta()), p.reward)
    with pytest.raises(MDPValidationError, match="reward_features"):
        from_gymnasium(env, reward_features="nope")
    with pytest.raises(MDPValidationError, match="obs_features"):
        from_gymnasium(env, obs_features="nope")
    with pytest.raises(MDPValidationError, match="transition table"):
        from_gymnasium(gym.make("CartPole-v1"))
    assert p.mdp().initial[0] == 1.0
    u = from_gymnasium(env, initial="uniform").mdp().initial
    assert u[0] == pytest.approx(1 / 11)  # 16 cells less 4 holes and the goal


def test_problem_is_picklable_for_worker_processes():
    import pickle

    prob = from_gymnasium(make("FrozenLake", is_slippery=False), discount=0.9)
    back = pickle.loads(pickle.dumps(prob))
    assert isinstance(back, TabularProblem) and back.name == prob.name
    torch.testing.assert_close(back.expert_policy(), prob.expert_policy())


# ---------------------------------------------------------------------- seals
seals_installed = importlib.util.find_spec("seals") is not None
needs_seals = pytest.mark.skipif(not seals_installed, reason="seals not installed")


@needs_seals
def test_from_seals_cliff_world():
    import seals  # noqa: F401  (registers the ids)

    env = gym.make("seals/CliffWorld7x4-v0")
    pomdp = env.unwrapped
    prob = from_seals(env)
    m = prob.mdp()
    np.testing.assert_array_equal(m.dense_transitions().numpy(), pomdp.transition_matrix)
    np.testing.assert_array_equal(prob.reward.numpy(),
                                  np.broadcast_to(pomdp.reward_matrix[:, None], (28, 4)))
    assert m.horizon == 9 and m.discount == 1.0
    np.testing.assert_array_equal(m.initial.numpy(), pomdp.initial_state_dist)
    # psi: the one-hot observation matrix, then a one-hot of the action
    np.testing.assert_array_equal(m.obs_features[:, 2, :28].numpy(), pomdp.observation_matrix)
    assert m.obs_features[:, :, 28:].argmax(-1).tolist() == [[0, 1, 2, 3]] * 28
    # reward features: seals' feature matrix (one-hot states)
    np.testing.assert_array_equal(m.reward_features[:, 1].numpy(), pomdp.feature_matrix)
    noisy, truth = prob.simulate(3, 9, 0.1, torch.Generator().manual_seed(0))
    assert prob.expert_policy().shape == (9, 28, 4) and len(truth[0]) == 9


@needs_seals
def test_from_seals_refuses_real_valued_observations_and_reads_other_models():
    import seals  # noqa: F401
    from seals.base_envs import TabularModelPOMDP

    with pytest.raises(MDPValidationError, match="real-valued observations.*'binary'"):
        from_seals(gym.make("seals/CliffWorld7x4XY-v0"))
    prob = from_seals(gym.make("seals/CliffWorld7x4XY-v0"), obs_features="binary")
    assert prob.mdp().num_obs_features == 5 + 4
    risky = from_seals(gym.make("seals/RiskyPath-v0"))  # horizon from the TimeLimit
    assert risky.mdp().horizon == 5
    rng = np.random.default_rng(0)
    T = rng.dirichlet(np.ones(3), size=(3, 2))
    R = rng.normal(size=(3, 2, 3))
    pomdp = TabularModelPOMDP(transition_matrix=T, reward_matrix=R,
                              observation_matrix=np.eye(3, dtype=np.int64), horizon=4,
                              initial_state_dist=np.ones(3) / 3)
    prob = from_seals(pomdp, discount=0.9)
    np.testing.assert_allclose(prob.reward.numpy(), (T * R).sum(-1))
    assert prob.mdp().discount == 0.9
    with pytest.raises(MDPValidationError, match="not a seals tabular model"):
        from_seals(make("FrozenLake"))


# ---------------------------------------------------------------------- imitation
imitation_installed = importlib.util.find_spec("imitation") is not None


@pytest.mark.skipif(imitation_installed, reason="imitation is installed")
def test_imitation_converters_name_the_extra():
    with pytest.raises(MissingExtraError, match=r"rimeo_ppl\[peers\]"):
        to_imitation([Trajectory([0, 1], [1, 0])])


@pytest.mark.skipif(not imitation_installed, reason="imitation not installed")
def test_imitation_round_trip_and_confidence_in_infos():
    from imitation.data import types

    trajs = [NoisyTrajectory([0, 1, 2], [1, 0, 1], [0.5, None, 0.25]),
             NoisyTrajectory([3, 2], [0, 0])]
    out = to_imitation(trajs, final_states=[3, 1], reward=torch.ones(4, 2))
    assert all(isinstance(t, types.TrajectoryWithRew) for t in out)
    assert out[0].obs.tolist() == [0, 1, 2, 3] and out[0].acts.tolist() == [1, 0, 1]
    assert [d.get("confidence") for d in out[0].infos] == [0.5, None, 0.25]
    assert out[1].infos is None
    back = from_imitation(out)
    assert back == trajs  # missing scores stay missing
    truth = from_imitation(out, observed=False)
    assert all(type(t) is Trajectory for t in truth)
    short = to_imitation([Trajectory([0, 1, 2], [1, 0, 1])], drop_last=True)
    assert short[0].obs.tolist() == [0, 1, 2] and short[0].acts.tolist() == [1, 0]
    onehot = types.Trajectory(obs=np.eye(4)[[0, 2, 1]], acts=np.array([1, 0]), infos=None,
                              terminal=True)
    assert from_imitation([onehot])[0].states.tolist() == [0, 2]
    assert from_imitation([onehot])[0].confidence.isnan().all()


@pytest.mark.skipif(not imitation_installed, reason="imitation not installed")
def test_imitation_rollouts_of_a_converted_environment():
    """imitation's own rollout collection on FrozenLake, read back as trajectories."""
    from imitation.data import rollout
    from imitation.policies.base import RandomPolicy
    from stable_baselines3.common.vec_env import DummyVecEnv

    prob = from_gymnasium(make("FrozenLake", is_slippery=False))
    venv = DummyVecEnv([lambda: make("FrozenLake", is_slippery=False)])
    rng = np.random.default_rng(0)
    trajs = rollout.generate_trajectories(
        RandomPolicy(venv.observation_space, venv.action_space), venv,
        rollout.make_sample_until(min_episodes=3), rng=rng)
    ours = from_imitation(trajs, observed=False, mdp=prob.mdp())
    T = prob.mdp().dense_transitions()
    for tr, imi in zip(ours, trajs):
        nxt = list(tr.states[1:].tolist()) + [int(imi.obs[-1])]
        assert all(T[s, a, s2] == 1 for s, a, s2 in zip(tr.states.tolist(),
                                                        tr.actions.tolist(), nxt))
