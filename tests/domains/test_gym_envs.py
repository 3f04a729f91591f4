"""Gymnasium environments of the tabular domains: API, determinism, dynamics, rewards."""

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import rimeo_ppl.domains.onion_sorting as onion  # noqa: E402
import rimeo_ppl.domains.perimeter_patrol as patrol  # noqa: E402
from rimeo_ppl.domains.gym_envs import (  # noqa: E402
    ENV_IDS,
    MAX_EPISODE_STEPS,
    TabularMDPEnv,
    register_envs,
)

DOMAINS = {"rimeo/OnionSorting-v0": onion, "rimeo/PerimeterPatrol-v0": patrol}


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_check_env_and_spaces(env_id):
    assert set(register_envs()) == set(ENV_IDS)  # idempotent
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    m = DOMAINS[env_id].mdp()
    assert env.observation_space == gym.spaces.Discrete(m.num_states)
    assert env.action_space == gym.spaces.Discrete(m.num_actions)
    s, info = env.reset(seed=0)
    assert env.observation_space.contains(s)
    assert info["state_name"] == m.state_names[s]
    assert info["action_mask"].tolist() == m.allowed[s].to(torch.int8).tolist()
    env.close()


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_seeded_determinism_and_truncation(env_id):
    def episode(seed):
        env = gym.make(env_id)
        s, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [s]
        for t in range(MAX_EPISODE_STEPS):
            s, r, term, trunc, _ = env.step(env.action_space.sample())
            out += [s, r]
            assert not term
            assert trunc == (t == MAX_EPISODE_STEPS - 1)
        return out

    a, b, c = episode(3), episode(3), episode(4)
    assert a == b
    assert a != c


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_rewards_are_the_true_reward(env_id):
    dom = DOMAINS[env_id]
    m = dom.mdp()
    env = gym.make(env_id, invalid_action_reward=-2.5).unwrapped
    env.reset(seed=0)
    r = (m.reward_features @ dom.true_theta()).numpy()
    allowed = m.allowed.numpy()
    for s in range(m.num_states):
        for a in range(m.num_actions):
            env.state = s
            _, reward, _, _, info = env.step(a)
            assert info["allowed"] == bool(allowed[s, a])
            assert reward == (pytest.approx(r[s, a], abs=1e-12) if allowed[s, a] else -2.5)


def test_disallowed_action_is_a_no_op():
    m = onion.mdp()
    env = gym.make("rimeo/OnionSorting-v0").unwrapped
    env.reset(seed=1)
    bad = (~m.allowed).nonzero()
    assert len(bad) > 0
    for s, a in bad.tolist():
        env.state = s
        nxt, reward, _, _, info = env.step(a)
        assert nxt == s and reward == 0.0 and not info["allowed"]


def _empirical_check(env: TabularMDPEnv, T: np.ndarray, pairs, n: int) -> None:
    """Next-state frequencies of ``n`` steps from each (s, a) within 5 binomial sigmas
    (plus 1/n) of ``T[s, a]``; zero-probability states never occur."""
    for s, a in pairs:
        counts = np.zeros(T.shape[-1])
        for _ in range(n):
            env.state = s
            nxt, *_ = env.step(a)
            counts[nxt] += 1
        p = T[s, a]
        freq = counts / n
        assert (counts[p == 0] == 0).all(), (s, a)
        tol = 5 * np.sqrt(p * (1 - p) / n) + 1.0 / n
        assert (np.abs(freq - p) <= tol).all(), (s, a, freq[p > 0], p[p > 0])


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_empirical_transitions_match_the_mdp(env_id):
    m = DOMAINS[env_id].mdp()
    env = gym.make(env_id).unwrapped
    env.reset(seed=123)
    T = m.dense_transitions().numpy()
    allowed = m.allowed.numpy()
    rng = np.random.default_rng(0)
    # every allowed pair with more than one outcome in onion sorting; a sample in patrol
    pairs = [(s, a) for s in range(m.num_states) for a in range(m.num_actions)
             if allowed[s, a] and (T[s, a] > 0).sum() > 1]
    assert pairs
    if len(pairs) > 12:
        pairs = [pairs[i] for i in rng.choice(len(pairs), 12, replace=False)]
    _empirical_check(env, T, pairs, n=2000)


def test_initial_distribution():
    m = onion.mdp()
    env = gym.make("rimeo/OnionSorting-v0").unwrapped
    env.reset(seed=5)
    n = 4000
    counts = np.bincount([env.reset()[0] for _ in range(n)], minlength=m.num_states)
    p = m.initial.numpy()
    assert (counts[p == 0] == 0).all()
    assert (np.abs(counts / n - p) <= 5 * np.sqrt(p * (1 - p) / n) + 1 / n).all()


def test_step_errors():
    env = TabularMDPEnv(patrol.mdp(), patrol.true_theta())
    with pytest.raises(gym.error.ResetNeeded):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(7)
    env = TabularMDPEnv(patrol.mdp(), patrol.true_theta(), max_episode_steps=2,
                        render_mode="ansi")
    s, info = env.reset(seed=0)
    assert env.render() == info["state_name"] + "\n"
    assert not env.step(3)[3] and env.step(3)[3]
