"""Gymnasium environments for the tabular domains (optional extra ``gym``: gymnasium).

:class:`TabularMDPEnv` wraps any :class:`rimeo_ppl.mdp.TabularMDP` with a reward vector
``theta``:

* **spaces**: ``Discrete(S)`` observations (the MDP's state index; names in
  ``info["state_name"]``) and ``Discrete(A)`` actions (``mdp.action_names``);
* **reset**: ``s_0 ~ mdp.initial`` from the env's seeded generator (``reset(seed=...)``);
* **step**: ``s' ~ T(. | s, a)`` (the MDP's transitions) and reward ``r(s, a) = phi(s, a)
  @ theta`` (the domain's true reward, :func:`true_theta`);
* **disallowed actions** (``mdp.allowed[s, a]`` false; onion sorting has some, e.g.
  ``Inspect`` with an empty hand): a **no-op**: the state stays, the reward is
  ``invalid_action_reward`` (default ``0.0``; set it negative to penalize) and
  ``info["allowed"]`` is ``False``.  ``info["action_mask"]`` (``int8 [A]``) and
  :meth:`TabularMDPEnv.action_masks` give the allowed actions of the current state;
* **episodes**: the domains are infinite-horizon (discounted), so episodes never terminate;
  they are truncated after ``max_episode_steps`` steps (the registered ids use 100 through
  gymnasium's ``TimeLimit``; a directly constructed env truncates only if given
  ``max_episode_steps``).

Registered ids (:func:`register_envs`, called on import)::

    import gymnasium as gym
    import rimeo_ppl.domains.gym_envs  # noqa: F401  (registers the ids)

    env = gym.make("rimeo/OnionSorting-v0")      # 19 states, 5 actions
    env = gym.make("rimeo/PerimeterPatrol-v0")   # 124 states, 4 actions

Keyword arguments of ``gym.make`` go to the factory (``invalid_action_reward``,
``theta``, ``render_mode="ansi"``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rimeo_ppl.mdp import MDPValidationError, TabularMDP

__all__ = [
    "ENV_IDS",
    "MAX_EPISODE_STEPS",
    "TabularMDPEnv",
    "make_onion_sorting_env",
    "make_perimeter_patrol_env",
    "register_envs",
]

#: Steps before truncation for the registered ids.
MAX_EPISODE_STEPS = 100
#: Registered id -> entry point.
ENV_IDS = {
    "rimeo/OnionSorting-v0": "rimeo_ppl.domains.gym_envs:make_onion_sorting_env",
    "rimeo/PerimeterPatrol-v0": "rimeo_ppl.domains.gym_envs:make_perimeter_patrol_env",
}


class TabularMDPEnv(gym.Env):
    """A :class:`~rimeo_ppl.mdp.TabularMDP` as a gymnasium environment (module docstring).

    Args:
        mdp: the MDP (transitions, initial distribution, reward features, allowed mask).
        theta: reward weights ``[K]``; ``r(s, a) = phi(s, a) @ theta``.
        invalid_action_reward: reward of a disallowed action (a no-op).
        max_episode_steps: truncate after this many steps (``None``: never).
        render_mode: ``None`` or ``"ansi"`` (the current state's name).
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, mdp: TabularMDP, theta, *, invalid_action_reward: float = 0.0,
                 max_episode_steps: int | None = None, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise MDPValidationError("render_mode", "expected None or 'ansi'",
                                     value=render_mode)
        if max_episode_steps is not None and max_episode_steps <= 0:
            raise MDPValidationError("max_episode_steps", "must be positive",
                                     value=max_episode_steps)
        self.mdp = mdp
        self.render_mode = render_mode
        self.max_episode_steps = max_episode_steps
        self.invalid_action_reward = float(invalid_action_reward)
        S, A = mdp.num_states, mdp.num_actions
        self.allowed = mdp.allowed.numpy().astype(bool)                    # [S, A]
        T = mdp.dense_transitions().to(dtype=mdp.dtype).numpy().astype(np.float64)
        stay = np.broadcast_to(np.eye(S)[:, None, :], (S, A, S))
        self.transitions = np.where(self.allowed[..., None], T, stay)      # [S, A, S]
        self._cum = np.cumsum(self.transitions, -1)
        self._cum[..., -1] = 1.0  # guard against round-off in the last bin
        r = mdp.rewards(theta).numpy().astype(np.float64)
        self.reward_table = np.where(self.allowed, r, self.invalid_action_reward)  # [S, A]
        p0 = mdp.initial.numpy().astype(np.float64)
        self.initial = p0 / p0.sum()
        self.observation_space = spaces.Discrete(S)
        self.action_space = spaces.Discrete(A)
        self.state: int | None = None
        self._steps = 0

    def action_masks(self) -> np.ndarray:
        """``int8 [A]``: 1 for the actions allowed in the current state."""
        if self.state is None:
            raise gym.error.ResetNeeded("call reset() first")
        return self.allowed[self.state].astype(np.int8)

    def _info(self, allowed: bool = True) -> dict[str, Any]:
        return {"state_name": self.mdp.state_names[self.state], "allowed": allowed,
                "action_mask": self.action_masks()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = int(self.np_random.choice(len(self.initial), p=self.initial))
        self._steps = 0
        return self.state, self._info()

    def step(self, action):
        if self.state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        a = int(action)
        if not self.action_space.contains(a):
            raise MDPValidationError("action", f"expected 0 <= action < "
                                     f"{self.action_space.n}", value=action)
        s = self.state
        reward = float(self.reward_table[s, a])
        u = self.np_random.random()
        self.state = int(np.searchsorted(self._cum[s, a], u, side="right"))
        self._steps += 1
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        return self.state, reward, False, bool(truncated), self._info(bool(self.allowed[s, a]))

    def render(self):
        if self.render_mode == "ansi":
            return "" if self.state is None else f"{self.mdp.state_names[self.state]}\n"
        return None


def make_onion_sorting_env(theta=None, **kwargs) -> TabularMDPEnv:
    """The onion-sorting MDP (:mod:`rimeo_ppl.domains.onion_sorting.mdp`) with its true reward."""
    from .onion_sorting import mdp, true_theta

    return TabularMDPEnv(mdp(), true_theta() if theta is None else theta, **kwargs)


def make_perimeter_patrol_env(theta=None, **kwargs) -> TabularMDPEnv:
    """The perimeter-patrol MDP (:mod:`rimeo_ppl.domains.perimeter_patrol.mdp`), true reward."""
    from .perimeter_patrol import mdp, true_theta

    return TabularMDPEnv(mdp(), true_theta() if theta is None else theta, **kwargs)


def register_envs() -> list[str]:
    """Register :data:`ENV_IDS` with gymnasium (idempotent); returns the ids."""
    for env_id, entry in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, max_episode_steps=MAX_EPISODE_STEPS)
    return list(ENV_IDS)


register_envs()
