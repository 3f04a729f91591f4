"""Bring your own problem: converters from gymnasium, seals and imitation.

* :func:`from_gymnasium` reads a discrete environment with a transition table
  ``env.unwrapped.P[s][a] = [(prob, next_state, reward, terminated), ...]`` (the toy-text
  environments FrozenLake, CliffWalking, Taxi);
* :func:`from_seals` reads a seals tabular environment (``TabularModelPOMDP`` /
  ``TabularModelMDP``: transition, reward and observation matrices, initial
  distribution, horizon, feature matrix);
* :func:`to_imitation` / :func:`from_imitation` convert trajectories to and from
  ``imitation.data.types.Trajectory``.

Both MDP converters return a :class:`~rimeo_ppl.problem.TabularProblem` (the core problem
type, re-exported here): the :class:`~rimeo_ppl.mdp.TabularMDP` (reward features ``phi``
and binary observation features ``psi``), the environment's expected reward ``r(s, a)``,
its expert (an optimal policy under that reward) and a simulated noisy perception (Eq. 6
on ``psi``), so the experiment runner takes it as ``ExperimentSpec(domain=problem, ...)``.

Features (the choices; all documented per argument):

* reward features ``phi``: ``"state"`` (one-hot of the state, the tabular IRL default),
  ``"state_action"`` (one-hot of the pair), ``"reward"`` (the single feature ``r(s, a)``,
  true weight 1), seals' ``"features"`` (its ``feature_matrix``), or an ``[S, A, K]`` array;
* observation features ``psi`` (binary, Section 4): ``"binary"`` (the bits of the state
  index, then a one-hot of the action: every pair has its own vector, and a flipped bit is
  a perceived neighbouring index), ``"onehot"`` (one-hot state, then one-hot action), or
  an ``[S, A, M]`` binary array.  seals' observation matrices are used when they are
  binary (one-hot CliffWorld); real-valued ones (CliffWorld ``XY``, Random) have no
  binary reading and are refused with a message naming the alternatives.

Terminal transitions (``terminated=True`` in ``P``) lead into absorbing states in the
discounted MDP (``terminal="absorb"``: every action of a state entered by a terminal
transition stays there with reward 0), or are ignored (``terminal="ignore"``).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from .data import (
    DataValidationError,
    NoisyTrajectory,
    Trajectory,
    _long_vector,
    _numeric_tensor,
    trajectory_list,
    validate_trajectories,
)
from .extras import require
from .mdp import (
    DTYPE,
    PROB_TOL,
    MDPValidationError,
    TabularMDP,
    _check_finite,
    _dense,
)
from .problem import SimulationInfo, TabularProblem

__all__ = [
    "GYMNASIUM_IDS",
    "SimulationInfo",
    "TabularProblem",
    "binary_codes",
    "from_gymnasium",
    "from_imitation",
    "from_seals",
    "gymnasium_id",
    "to_imitation",
]

#: Action names of the toy-text environments, by class name.
ACTION_NAMES = {
    "FrozenLakeEnv": ("Left", "Down", "Right", "Up"),
    "CliffWalkingEnv": ("Up", "Right", "Down", "Left"),
    "TaxiEnv": ("South", "North", "East", "West", "Pickup", "Dropoff"),
}


def binary_codes(n: int) -> torch.Tensor:
    """``[n, ceil(log2 n)]`` (at least one column): the bits of ``0 .. n-1``, lowest first."""
    bits = max(1, math.ceil(math.log2(n))) if n > 1 else 1
    idx = torch.arange(n)
    return ((idx[:, None] >> torch.arange(bits)) & 1).to(DTYPE)


# ---------------------------------------------------------------------- features
def _reward_features(kind, reward: torch.Tensor, state_features: torch.Tensor | None
                     ) -> tuple[torch.Tensor, list[str] | None, torch.Tensor | None]:
    """``(phi [S, A, K], names, theta or None)`` for a reward-feature choice."""
    S, A = reward.shape
    if isinstance(kind, str):
        if kind == "state":
            return (torch.eye(S, dtype=DTYPE)[:, None, :].expand(S, A, S).clone(),
                    [f"state={s}" for s in range(S)], None)
        if kind == "state_action":
            return (torch.eye(S * A, dtype=DTYPE).reshape(S, A, S * A),
                    [f"pair={s},{a}" for s in range(S) for a in range(A)],
                    reward.reshape(-1).clone())
        if kind == "reward":
            return reward[..., None].clone(), ["reward"], torch.ones(1, dtype=DTYPE)
        if kind == "features" and state_features is not None:
            F = state_features.shape[1]
            return (state_features[:, None, :].expand(S, A, F).clone(),
                    [f"feature{j}" for j in range(F)], None)
        raise MDPValidationError("reward_features", "expected 'state', 'state_action', "
                                 "'reward'" + (", 'features'" if state_features is not None
                                               else "") + " or an [S, A, K] array",
                                 value=kind)
    phi = _dense(kind, "reward_features")
    if phi.dim() != 3 or tuple(phi.shape[:2]) != (S, A) or phi.shape[2] == 0:
        raise MDPValidationError("reward_features", f"expected [{S}, {A}, K]",
                                 value=tuple(phi.shape))
    _check_finite(phi, "reward_features")
    return phi, None, None


def _obs_features(kind, S: int, A: int, action_names: Sequence[str],
                  state_obs: torch.Tensor | None = None, state_obs_field: str = ""
                  ) -> tuple[torch.Tensor, list[str]]:
    """``(psi [S, A, M], names)``: a state part (binary code, one-hot, or a binary state
    observation matrix) followed by a one-hot of the action."""
    if not isinstance(kind, str):
        psi = _dense(kind, "obs_features")
        if psi.dim() != 3 or tuple(psi.shape[:2]) != (S, A):
            raise MDPValidationError("obs_features", f"expected [{S}, {A}, M]",
                                     value=tuple(psi.shape))
        return psi, [f"psi{j}" for j in range(psi.shape[2])]
    if kind == "binary":
        part = binary_codes(S)
        names = [f"state_bit{j}" for j in range(part.shape[1])]
    elif kind == "onehot":
        part, names = torch.eye(S, dtype=DTYPE), [f"state={s}" for s in range(S)]
    elif kind == "auto" and state_obs is not None:
        part = state_obs.to(DTYPE)
        nonbin = (part != 0) & (part != 1)
        if nonbin.any():
            s, j = (int(i) for i in nonbin.nonzero()[0])
            raise MDPValidationError(
                state_obs_field, "real-valued observations have no binary reading as "
                "observation features psi (Section 4); pass obs_features='binary' (the bits "
                "of the state index), 'onehot', or an [S, A, M] binary array", (s, j),
                float(part[s, j]))
        names = [f"obs{j}" for j in range(part.shape[1])]
    elif kind == "auto":
        return _obs_features("binary", S, A, action_names)
    else:
        raise MDPValidationError("obs_features", "expected 'binary', 'onehot'"
                                 + (", 'auto'" if state_obs is not None else "")
                                 + " or an [S, A, M] binary array", value=kind)
    M = part.shape[1]
    psi = torch.cat([part[:, None, :].expand(S, A, M),
                     torch.eye(A, dtype=DTYPE)[None, :, :].expand(S, A, A)], -1)
    return psi, names + [f"action={a}" for a in action_names]


def _initial(initial, default, S: int, absorbing: torch.Tensor | None = None) -> torch.Tensor:
    if initial is None:
        if default is None:
            raise MDPValidationError("initial", "the environment has no initial state "
                                     "distribution; pass initial= ('uniform' or [S])")
        return _dense(default, "initial_state_dist")
    if isinstance(initial, str):
        if initial != "uniform":
            raise MDPValidationError("initial", "expected 'uniform' or an [S] array",
                                     value=initial)
        keep = torch.ones(S, dtype=torch.bool) if absorbing is None else ~absorbing
        return keep.to(DTYPE) / keep.sum()
    return _dense(initial, "initial")


# ---------------------------------------------------------------------- gymnasium
#: The toy-text ids of each gymnasium series (the converters read both).
GYMNASIUM_IDS = {
    "0.29": ("FrozenLake-v1", "FrozenLake8x8-v1", "CliffWalking-v0", "Taxi-v3"),
    "1.x": ("FrozenLake-v1", "FrozenLake8x8-v1", "CliffWalking-v1", "CliffWalkingSlippery-v1",
            "Taxi-v4"),
}


def gymnasium_id(name: str) -> str:
    """The installed gymnasium's id for ``name``: an unversioned name (``"CliffWalking"``)
    gives its newest registered version (``CliffWalking-v0`` on gymnasium 0.29,
    ``CliffWalking-v1`` on 1.x); a versioned id is returned if registered, else refused
    with the versions that are."""
    gym = require("gymnasium", "gym", "Making a gymnasium environment")
    if not isinstance(name, str) or not name:
        raise MDPValidationError("env", "expected a gymnasium id such as 'FrozenLake-v1'",
                                 value=name)
    namespace = name.partition("/")[0] if "/" in name else None
    if namespace and not any(k.startswith(namespace + "/") for k in gym.registry):
        try:  # seals registers its environments on import
            importlib.import_module(namespace)
        except ImportError:
            pass
    registry = gym.registry
    base, _, version = name.rpartition("-v")
    if not (base and version.isdigit()):
        base = name
    if base != name and name in registry and not _deprecated(registry[name]):
        return name
    known = sorted((k for k in registry if k.rpartition("-v")[0] == base
                    and k.rpartition("-v")[2].isdigit() and not _deprecated(registry[k])),
                   key=lambda k: int(k.rpartition("-v")[2]))
    if base == name and known:
        return known[-1]
    raise MDPValidationError("env", f"gymnasium {getattr(gym, '__version__', '?')} has no "
                             f"environment {name!r}" + (f" (it has {', '.join(known)})" if known
                                                        else ""), value=name)


def _deprecated(spec) -> bool:
    entry = getattr(spec, "entry_point", None)
    return entry is None or (isinstance(entry, str) and "deprecat" in entry.lower())


def from_gymnasium(env, *, discount: float = 0.95, horizon: int | None = None,
                   reward_features="state", obs_features="binary",
                   terminal: str = "absorb", initial=None,
                   noisy_features: Sequence[str] | None = None,
                   name: str | None = None, make_kwargs: Mapping[str, Any] | None = None
                   ) -> TabularProblem:
    """A :class:`TabularProblem` from a discrete gymnasium environment with ``unwrapped.P``.

    Args:
        env: e.g. ``gym.make("FrozenLake-v1", map_name="8x8")``, ``"CliffWalking-v1"`` (or
            ``-v0`` on gymnasium 0.29), ``"Taxi-v4"`` (``-v3`` on 0.29).  Wrappers are
            looked through (``env.unwrapped``).  A string is made with ``gym.make`` (an
            unversioned name: the installed version's id, :func:`gymnasium_id`).
        make_kwargs: keyword arguments of ``gym.make`` for a string ``env``
            (``{"map_name": "8x8"}``).
        discount, horizon: the MDP's (the environment has none; ``horizon=None`` is the
            discounted infinite horizon).
        reward_features, obs_features: see the module docstring.
        terminal: ``"absorb"`` (states entered by a terminal transition become absorbing,
            reward 0) or ``"ignore"``.
        initial: ``None`` (the environment's ``initial_state_distrib``), ``"uniform"``
            (over the non-absorbing states) or an ``[S]`` array.
        noisy_features: observation features a float noise perturbs (default: all).
        name: a label (default: the environment's id).
    """
    if isinstance(env, str):
        gym = require("gymnasium", "gym", "Making a gymnasium environment")
        env = gym.make(gymnasium_id(env), **dict(make_kwargs or {}))
    elif make_kwargs:
        raise MDPValidationError("make_kwargs", "only for an environment given by its id",
                                 value=sorted(make_kwargs))
    base = getattr(env, "unwrapped", env)
    table = getattr(base, "P", None)
    if not isinstance(table, Mapping) and not isinstance(table, Sequence):
        raise MDPValidationError("env", "expected a discrete environment with a transition "
                                 "table unwrapped.P[s][a] (FrozenLake, CliffWalking, Taxi)",
                                 value=type(base).__name__)
    S = _discrete_n(getattr(base, "observation_space", None), "env.observation_space")
    A = _discrete_n(getattr(base, "action_space", None), "env.action_space")
    if terminal not in ("absorb", "ignore"):
        raise MDPValidationError("terminal", "expected 'absorb' or 'ignore'", value=terminal)
    arr = _transition_rows(table, S, A)
    s_i, a_i, s2_i = (torch.as_tensor(arr[:, k], dtype=torch.long) for k in (0, 1, 3))
    prob = torch.as_tensor(arr[:, 2], dtype=DTYPE)
    T = torch.zeros(S, A, S, dtype=DTYPE)
    T.index_put_((s_i, a_i, s2_i), prob, accumulate=True)
    reward = torch.zeros(S, A, dtype=DTYPE)
    reward.index_put_((s_i, a_i), prob * torch.as_tensor(arr[:, 4], dtype=DTYPE),
                      accumulate=True)
    absorbing = torch.zeros(S, dtype=torch.bool)
    if terminal == "absorb":
        absorbing[s2_i[torch.as_tensor(arr[:, 5] > 0)]] = True
        idx = absorbing.nonzero().squeeze(1)
        T[idx] = 0.0
        T[idx[:, None], torch.arange(A)[None, :], idx[:, None]] = 1.0  # self-loops
        reward[absorbing] = 0.0
    p0 = _initial(initial, getattr(base, "initial_state_distrib", None), S, absorbing)
    cls = type(base).__name__
    actions = list(ACTION_NAMES.get(cls, [f"a{a}" for a in range(A)]))[:A]
    if len(actions) < A:
        actions = [f"a{a}" for a in range(A)]
    phi, phi_names, theta = _reward_features(reward_features, reward, None)
    psi, psi_names = _obs_features(obs_features, S, A, actions)
    mdp = TabularMDP(T, phi, p0, discount, horizon, obs_features=psi,
                     state_names=_state_names(base, S), action_names=actions,
                     reward_feature_names=phi_names, obs_feature_names=psi_names)
    spec = getattr(env, "spec", None)
    label = name or (spec.id if spec is not None and getattr(spec, "id", None) else cls)
    return TabularProblem(label, mdp, reward, theta, noisy_features)


def _discrete_n(space, field: str) -> int:
    """The size of a gymnasium ``Discrete`` space (starting at 0)."""
    n = getattr(space, "n", None)
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)):
        raise MDPValidationError(field, "expected a Discrete space (a transition table needs "
                                 "finitely many states and actions)",
                                 value=type(space).__name__)
    start = getattr(space, "start", 0)
    if not isinstance(start, (int, np.integer)) or int(start) != 0 or int(n) <= 0:
        raise MDPValidationError(field, "expected a non-empty Discrete space starting at 0",
                                 value=(int(n), start))
    return int(n)


def _transition_rows(table, S: int, A: int) -> np.ndarray:
    """``P[s][a] = [(prob, next_state, reward, terminated, ...), ...]`` as rows ``(s, a,
    prob, next_state, reward, terminated)``, every field checked (MDPValidationError
    ``env.P[s, a, k]``)."""
    rows = []
    for s in range(S):
        try:
            per_state = table[s]
        except (KeyError, IndexError, TypeError):
            raise MDPValidationError("env.P", "missing state", s) from None
        for a in range(A):
            try:
                entries = list(per_state[a])
            except (KeyError, IndexError, TypeError):
                raise MDPValidationError("env.P", "missing action", (s, a)) from None
            if not entries:
                raise MDPValidationError("env.P", "no transitions (the probabilities must "
                                         "sum to 1)", (s, a))
            total = 0.0
            for k, entry in enumerate(entries):
                rows.append((s, a, *_transition_entry(entry, S, (s, a, k))))
                total += rows[-1][2]
            if not abs(total - 1.0) <= PROB_TOL:
                raise MDPValidationError("env.P", "transition probabilities must sum to 1",
                                         (s, a), total)
    return np.array(rows, dtype=np.float64)


def _transition_entry(entry, S: int, where: tuple) -> tuple:
    """``(prob, next_state, reward, terminated)`` of one ``P`` entry, checked."""
    def bad(msg, value):
        raise MDPValidationError("env.P", f"(prob, next_state, reward, terminated): {msg}",
                                 where, value)

    if isinstance(entry, (str, bytes, Mapping)) or not isinstance(entry, (Sequence,
                                                                           np.ndarray)):
        bad("expected a tuple", entry)
    if len(entry) < 4:
        bad(f"expected at least 4 fields, got {len(entry)}", tuple(entry))
    p, s2, r, done = entry[0], entry[1], entry[2], entry[3]
    numbers = (int, float, np.integer, np.floating)
    if isinstance(p, (bool, np.bool_)) or not isinstance(p, numbers) or not (
            0.0 <= float(p) <= 1.0):
        bad("prob must be a number in [0, 1]", p)
    if isinstance(s2, (bool, np.bool_)) or not isinstance(s2, numbers) or not (
            math.isfinite(float(s2)) and float(s2) == int(s2)):
        bad("next_state must be an integer index", s2)
    if not 0 <= int(s2) < S:
        bad(f"next_state out of range [0, {S})", s2)
    if isinstance(r, (bool, np.bool_)) or not isinstance(r, numbers) or not math.isfinite(
            float(r)):
        bad("reward must be a finite number", r)
    if not isinstance(done, (bool, np.bool_)) and not (
            isinstance(done, (int, np.integer)) and int(done) in (0, 1)):
        bad("terminated must be a bool", done)
    return float(p), int(s2), float(r), float(bool(done))


def _state_names(base, S: int) -> list[str]:
    """Grid cells ``"r,c:X"`` for environments with a ``desc`` map (FrozenLake)."""
    desc = getattr(base, "desc", None)
    grid = None if desc is None else np.asarray(desc)
    if grid is None or grid.ndim != 2 or grid.size != S:
        return [f"s{s}" for s in range(S)]
    cells = [c.decode() if isinstance(c, bytes) else str(c) for c in grid.flat]
    ncol = grid.shape[1]
    return [f"{s // ncol},{s % ncol}:{cells[s]}" for s in range(S)]


# ---------------------------------------------------------------------- seals
def from_seals(env_or_pomdp, *, discount: float | None = None, reward_features="features",
               obs_features="auto", initial=None,
               noisy_features: Sequence[str] | None = None,
               name: str | None = None) -> TabularProblem:
    """A :class:`TabularProblem` from a seals tabular environment.

    Reads ``transition_matrix`` ``[S, A, S]``, ``reward_matrix`` (``[S]``: the reward of
    the current state; ``[S, A]``; or ``[S, A, S]``, averaged over the next state),
    ``initial_state_dist``, ``horizon`` (else the ``max_episode_steps`` of the
    environment's spec; neither: infinite) and ``feature_matrix``.

    Args:
        env_or_pomdp: a ``seals.base_envs.TabularModelPOMDP`` / ``TabularModelMDP``, or an
            environment wrapping one (``gym.make("seals/CliffWorld7x4-v0")``).
        discount: default 1 for a finite horizon; an infinite horizon needs one below 1.
        reward_features: ``"features"`` (seals' ``feature_matrix``, one-hot states by
            default), ``"state"``, ``"state_action"``, ``"reward"`` or an array.
        obs_features: ``"auto"`` (a binary ``observation_matrix`` as the state part, else
            the binary code of the state; a real-valued one is refused), ``"binary"``,
            ``"onehot"`` or an ``[S, A, M]`` binary array.
        initial: ``None`` (``initial_state_dist``), ``"uniform"`` or ``[S]``.
    """
    base = getattr(env_or_pomdp, "unwrapped", env_or_pomdp)
    missing = [k for k in ("transition_matrix", "reward_matrix", "initial_state_dist")
               if not hasattr(base, k)]
    if missing:
        raise MDPValidationError("env_or_pomdp", f"not a seals tabular model (no "
                                 f"{', '.join(missing)})", value=type(base).__name__)
    T = _seals_array(base.transition_matrix, "transition_matrix")
    if T.dim() != 3 or T.shape[0] != T.shape[2] or 0 in T.shape:
        raise MDPValidationError("transition_matrix", "expected [S, A, S]",
                                 value=tuple(T.shape))
    S, A, _ = T.shape
    R = _seals_array(base.reward_matrix, "reward_matrix")
    if tuple(R.shape) not in ((S,), (S, A), (S, A, S)):
        raise MDPValidationError("reward_matrix", f"expected [{S}], [{S}, {A}] or "
                                 f"[{S}, {A}, {S}]", value=tuple(R.shape))
    if R.dim() == 1:
        reward = R[:, None].expand(S, A).clone()
    elif R.dim() == 2:
        reward = R.clone()
    else:
        reward = (T * R).sum(-1)
    horizon = getattr(base, "horizon", None)
    spec = getattr(env_or_pomdp, "spec", None)
    if horizon is None and spec is not None:  # gym.make's TimeLimit
        horizon = getattr(spec, "max_episode_steps", None)
    if discount is None:
        if horizon is None:
            raise MDPValidationError("discount", "an infinite-horizon environment needs a "
                                     "discount below 1")
        discount = 1.0
    feats = getattr(base, "feature_matrix", None)
    feats = None if feats is None else _seals_array(feats, "feature_matrix", (S,))
    phi, phi_names, theta = _reward_features(reward_features, reward, feats)
    obs = getattr(base, "observation_matrix", None)
    obs = None if obs is None else _seals_array(obs, "observation_matrix", (S,))
    actions = [f"a{a}" for a in range(A)]
    psi, psi_names = _obs_features(obs_features, S, A, actions, obs,
                                   f"{type(base).__name__}.observation_matrix")
    p0 = _initial(initial, base.initial_state_dist, S)
    mdp = TabularMDP(T, phi, p0, discount, horizon, obs_features=psi, action_names=actions,
                     reward_feature_names=phi_names, obs_feature_names=psi_names)
    label = name or (spec.id if spec is not None and getattr(spec, "id", None)
                     else type(base).__name__)
    return TabularProblem(label, mdp, reward, theta, noisy_features)


def _seals_array(x, field: str, rows: tuple | None = None) -> torch.Tensor:
    """A finite float64 array of a seals model (``rows``: a 2-D ``[S, F]`` matrix)."""
    t = _dense(x, field)
    if rows is not None and (t.dim() != 2 or t.shape[0] != rows[0] or t.shape[1] == 0):
        raise MDPValidationError(field, f"expected [{rows[0]}, F]", value=tuple(t.shape))
    _check_finite(t, field)
    return t


# ---------------------------------------------------------------------- imitation
def _imitation_types():
    return require("imitation.data.types", "peers", "Converting trajectories for imitation")


def to_imitation(trajectories: Sequence[Trajectory], *,
                 final_states: Sequence[int] | None = None, mdp: TabularMDP | None = None,
                 drop_last: bool = False, terminal: bool = True,
                 reward: torch.Tensor | None = None) -> list[Any]:
    """``imitation.data.types.Trajectory`` objects (``TrajectoryWithRew`` with ``reward``).

    imitation stores ``T + 1`` observations for ``T`` actions, so every pair is kept and the
    state after the last action comes from ``final_states`` (one per trajectory), else from
    ``mdp`` where that action's successor is deterministic; otherwise the call is refused
    (``drop_last=True`` drops each last action instead, making its state the final
    observation).  Then ``from_imitation(to_imitation(x, ...))`` equals ``x``
    (``observed=False`` for plain trajectories).  Observations are state indices; a
    NoisyTrajectory's scores go to ``infos[t]["confidence"]`` (missing scores are left
    out).  ``reward`` ``[S, A]`` gives ``rews[t] = reward[s_t, a_t]``.
    """
    types = _imitation_types()
    trajs = trajectory_list(trajectories)
    for n, tr in enumerate(trajs):
        if not isinstance(tr, Trajectory):
            raise DataValidationError(f"trajectories[{n}]", "expected a Trajectory",
                                      value=f"{type(tr).__module__}.{type(tr).__name__}")
        bad = (tr.states < 0) | (tr.actions < 0)
        if bad.any():
            t = int(bad.nonzero()[0, 0])
            raise DataValidationError(f"trajectories[{n}]", "indices must be non-negative",
                                      t, tr.pairs()[t])
    if mdp is not None:
        validate_trajectories(mdp, trajs, allow_disallowed=True)
    for name, flag in (("drop_last", drop_last), ("terminal", terminal)):
        if not isinstance(flag, bool):
            raise DataValidationError(name, "must be a bool", value=flag)
    R = None if reward is None else _reward_table(reward, mdp)
    finals = _final_states(trajs, final_states, mdp, drop_last)
    out = []
    for n, tr in enumerate(trajs):
        s, a = tr.states.numpy(), tr.actions.numpy()
        if finals is not None:
            obs, acts, steps = np.append(s, finals[n]), a, len(a)
        elif len(tr) >= 2:
            obs, acts, steps = s, a[:-1], len(a) - 1
        else:
            raise DataValidationError(f"trajectories[{n}]", "drop_last: a one-step "
                                      "trajectory would keep no action")
        infos = None
        if isinstance(tr, NoisyTrajectory) and tr.has_confidence:
            c = tr.confidence[:steps].tolist()
            infos = np.array([{} if v != v else {"confidence": v} for v in c], dtype=object)
        kwargs = dict(obs=obs.astype(np.int64), acts=acts.astype(np.int64), infos=infos,
                      terminal=terminal)
        if R is not None:
            st, ac = tr.states[:steps], tr.actions[:steps]
            bad = (st >= R.shape[0]) | (ac >= R.shape[1])
            if bad.any():
                t = int(bad.nonzero()[0, 0])
                raise DataValidationError(f"trajectories[{n}]", f"pair outside reward's "
                                          f"shape {tuple(R.shape)}", t, tr.pairs()[t])
            out.append(types.TrajectoryWithRew(rews=R[st, ac].numpy().astype(np.float32),
                                               **kwargs))
        else:
            out.append(types.Trajectory(**kwargs))
    return out


def _reward_table(reward, mdp: TabularMDP | None) -> torch.Tensor:
    R = _dense(reward, "reward")
    if R.dim() != 2 or (mdp is not None and tuple(R.shape) != (mdp.num_states,
                                                               mdp.num_actions)):
        want = "[S, A]" if mdp is None else f"[{mdp.num_states}, {mdp.num_actions}]"
        raise DataValidationError("reward", f"expected {want}", value=tuple(R.shape))
    _check_finite(R, "reward")
    return R


def _final_states(trajs: list, final_states, mdp: TabularMDP | None,
                  drop_last: bool) -> list[int] | None:
    """The state after each trajectory's last action (``None``: ``drop_last``)."""
    if final_states is not None:
        if drop_last:
            raise DataValidationError("drop_last", "give final_states or drop_last, not both")
        if isinstance(final_states, (str, bytes)) or not hasattr(final_states, "__len__"):
            raise DataValidationError("final_states", "expected one state index per "
                                      "trajectory", value=type(final_states).__name__)
        if len(final_states) != len(trajs):
            raise DataValidationError("final_states", f"expected {len(trajs)} states",
                                      value=len(final_states))
        items = final_states if torch.is_tensor(final_states) else list(final_states)
        for n, v in enumerate(items if isinstance(items, list) else []):
            if isinstance(v, (bool, np.bool_)):
                raise DataValidationError("final_states", "expected integer state indices",
                                          n, v)
        f = _long_vector(items, "final_states")
        S = None if mdp is None else mdp.num_states
        bad = (f < 0) | (f >= S) if S is not None else f < 0
        if bad.any():
            n = int(bad.nonzero()[0, 0])
            raise DataValidationError("final_states", "state index out of range"
                                      + ("" if S is None else f" [0, {S})"), n, int(f[n]))
        return f.tolist()
    if drop_last:
        return None
    if mdp is None:
        raise DataValidationError("final_states", "imitation stores the state after the "
                                  "last action: pass final_states= (one per trajectory), "
                                  "mdp= (deterministic last transitions), or drop_last=True")
    T = mdp.dense_transitions()
    last = torch.stack([torch.stack([t.states[-1], t.actions[-1]]) for t in trajs])
    rows = T[last[:, 0], last[:, 1]]  # [N, S]
    nxt = rows.argmax(-1)
    det = rows.gather(1, nxt[:, None]).squeeze(1) == 1
    if not det.all():
        n = int((~det).nonzero()[0, 0])
        raise DataValidationError(f"trajectories[{n}]", "the last action's successor is "
                                  "random under mdp: pass final_states= or drop_last=True",
                                  len(trajs[n]) - 1, trajs[n].pairs()[-1])
    return nxt.tolist()


def from_imitation(trajectories: Sequence[Any], *, observed: bool = True,
                   state_of: Callable[[np.ndarray], int] | None = None,
                   mdp: TabularMDP | None = None) -> list[Trajectory]:
    """Trajectories from ``imitation.data.types.Trajectory`` objects.

    The ``T + 1`` observations give the ``T`` states ``obs[:-1]`` (the final observation
    has no action).  Observations must be state indices, one-hot rows, or ``state_of(obs)``
    maps one observation to a state index.  With ``observed`` (default) the result is
    NoisyTrajectory objects: demonstrations as perceived, with the scores of
    ``infos[t]["confidence"]`` where present and no score elsewhere (see
    :class:`~rimeo_ppl.data.NoisyTrajectory`); ``observed=False`` gives ground-truth
    Trajectory objects.  With ``mdp`` the result is validated against it.
    """
    trajs = trajectory_list(trajectories)
    out: list[Trajectory] = []
    for n, tr in enumerate(trajs):
        field = f"trajectories[{n}]"
        if not (hasattr(tr, "obs") and hasattr(tr, "acts")):
            raise DataValidationError(field, "expected an imitation Trajectory (with obs "
                                      "and acts)", value=type(tr).__name__)
        acts = _long_vector(tr.acts, f"{field}.acts")
        if len(acts) == 0:
            raise DataValidationError(field, "no actions (a trajectory needs at least one "
                                      "step)")
        if state_of is None:
            obs = _numeric_tensor(tr.obs, f"{field}.obs").numpy()
        else:  # any observations: state_of reads them
            try:
                obs = list(tr.obs)
            except TypeError:
                raise DataValidationError(f"{field}.obs", "expected a sequence of "
                                          "observations", value=type(tr.obs).__name__
                                          ) from None
        nobs = len(obs) if isinstance(obs, list) or obs.ndim else 0
        if nobs != len(acts) + 1:
            raise DataValidationError(field, "expected len(obs) == len(acts) + 1",
                                      value=(nobs, len(acts)))
        states = _states_from_obs(obs[:-1], state_of, n)
        for name, v in (("states", states), ("acts", acts)):
            bad = v < 0
            if bad.any():
                t = int(bad.nonzero()[0, 0])
                raise DataValidationError(f"{field}.{name}", "indices must be "
                                          "non-negative", t, int(v[t]))
        if not observed:
            out.append(Trajectory(states, acts))
            continue
        out.append(NoisyTrajectory(states, acts, _confidences(tr, len(acts), field)))
    if mdp is not None:
        validate_trajectories(mdp, out, allow_disallowed=observed)
    return out


def _confidences(tr, T: int, field: str) -> list | None:
    """``infos[t]["confidence"]`` per step (``None`` where missing), checked."""
    infos = getattr(tr, "infos", None)
    if infos is None:
        return None
    if isinstance(infos, (str, bytes, Mapping)) or not hasattr(infos, "__len__"):
        raise DataValidationError(f"{field}.infos", "expected one dict per step",
                                  value=type(infos).__name__)
    if len(infos) != T:
        raise DataValidationError(f"{field}.infos", f"expected {T} entries (one per "
                                  "action)", value=len(infos))
    vals = []
    for t, d in enumerate(infos):
        v = d.get("confidence") if isinstance(d, Mapping) else None
        if v is not None and (isinstance(v, (bool, np.bool_)) or not isinstance(
                v, (int, float, np.integer, np.floating)) or not (
                v != v or 0.0 < float(v) <= 1.0)):
            raise DataValidationError(f"{field}.infos", "confidence must be a number in "
                                      "(0, 1] (or absent)", t, v)
        vals.append(None if v is None else float(v))
    return vals if any(v is not None for v in vals) else None


def _states_from_obs(obs: np.ndarray, state_of, n: int) -> torch.Tensor:
    field = f"trajectories[{n}].obs"
    if state_of is not None:
        return _long_vector([state_of(o) for o in obs], field)
    if obs.ndim == 1:
        return _long_vector(obs, field)
    if obs.ndim == 2 and np.isin(obs, (0, 1)).all() and (obs.sum(1) == 1).all():
        return torch.as_tensor(obs.argmax(1), dtype=torch.long)
    raise DataValidationError(field, "observations are neither state indices nor one-hot "
                              "rows; pass state_of=", value=obs.shape)
