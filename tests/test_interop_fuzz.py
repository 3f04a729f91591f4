"""Fuzz tests of the converters' boundary (rimeo_ppl.interop): malformed gymnasium ``P``
tables, seals-like models and imitation-like trajectories are refused with a RimeoError
(never a raw exception, never silently accepted); valid ones convert exactly."""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rimeo_ppl import interop
from rimeo_ppl.data import DataValidationError, NoisyTrajectory, Trajectory
from rimeo_ppl.errors import RimeoError
from rimeo_ppl.interop import from_gymnasium, from_imitation, from_seals, to_imitation
from rimeo_ppl.mdp import MDPValidationError, TabularMDP

FUZZ = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def refused(fn, *args, **kwargs) -> RimeoError:
    """``fn`` raises a RimeoError (any other exception, or none, fails the test)."""
    try:
        fn(*args, **kwargs)
    except RimeoError as exc:
        assert str(exc)
        return exc
    except Exception as exc:  # pragma: no cover - the bug this suite looks for
        pytest.fail(f"raw {type(exc).__name__}: {exc}")
    pytest.fail("accepted silently")


# ---------------------------------------------------------------------- gymnasium
class Discrete:
    def __init__(self, n, start=0):
        self.n, self.start = n, start


class Box:
    shape = (2,)


class ToyEnv:
    """A duck-typed toy-text environment: spaces and ``P[s][a]``."""

    def __init__(self, P, S, A):
        self.P = P
        self.observation_space = S if not isinstance(S, int) else Discrete(S)
        self.action_space = A if not isinstance(A, int) else Discrete(A)
        n = getattr(self.observation_space, "n", None)
        self.initial_state_distrib = np.full(n, 1.0 / n) if type(n) is int and n > 0 \
            else None

    @property
    def unwrapped(self):
        return self


def valid_table(S, A, seed):
    rng = np.random.default_rng(seed)
    P = {}
    for s in range(S):
        P[s] = {}
        for a in range(A):
            nxt = rng.choice(S, size=min(S, 2), replace=False)
            p = rng.dirichlet(np.ones(len(nxt)))
            P[s][a] = [(float(pi), int(s2), float(rng.normal()), False)
                       for pi, s2 in zip(p, nxt)]
    return P


GYM_MUTATIONS = {
    "missing state": lambda P, S, A: P.pop(S - 1),
    "missing action": lambda P, S, A: P[0].pop(A - 1),
    "empty entry list": lambda P, S, A: P[0].__setitem__(0, []),
    "next state out of range": lambda P, S, A: _set(P, 1, S + 3),
    "negative next state": lambda P, S, A: _set(P, 1, -1),
    "fractional next state": lambda P, S, A: _set(P, 1, 0.5),
    "bool next state": lambda P, S, A: _set(P, 1, True),
    "string next state": lambda P, S, A: _set(P, 1, "1"),
    "nan reward": lambda P, S, A: _set(P, 2, float("nan")),
    "inf reward": lambda P, S, A: _set(P, 2, float("inf")),
    "string reward": lambda P, S, A: _set(P, 2, "1"),
    "nan probability": lambda P, S, A: _set(P, 0, float("nan")),
    "probability above 1": lambda P, S, A: _set(P, 0, 1.5),
    "negative probability": lambda P, S, A: _set(P, 0, -0.1),
    "row sum off": lambda P, S, A: P[0].__setitem__(0, [(0.5, 0, 0.0, False)]),
    "two fields": lambda P, S, A: P[0].__setitem__(0, [(1.0, 0)]),
    "entry not a tuple": lambda P, S, A: P[0].__setitem__(0, [1.0]),
    "entry a string": lambda P, S, A: P[0].__setitem__(0, ["abcd"]),
    "terminated not a bool": lambda P, S, A: _set(P, 3, "yes"),
    "state row None": lambda P, S, A: P.__setitem__(0, None),
}


def _set(P, field, value):
    entry = list(P[0][0][0])
    entry[field] = value
    P[0][0][0] = tuple(entry)


@FUZZ
@given(S=st.integers(2, 6), A=st.integers(1, 4), seed=st.integers(0, 2**16),
       mutation=st.sampled_from(sorted(GYM_MUTATIONS)))
def test_from_gymnasium_refuses_malformed_tables(S, A, seed, mutation):
    P = valid_table(S, A, seed)
    GYM_MUTATIONS[mutation](P, S, A)
    exc = refused(from_gymnasium, ToyEnv(P, S, A))
    assert exc.field == "env.P" and exc.index is not None


@FUZZ
@given(S=st.integers(1, 6), A=st.integers(1, 4), seed=st.integers(0, 2**16))
def test_from_gymnasium_reads_valid_tables_exactly(S, A, seed):
    P = valid_table(S, A, seed)
    prob = from_gymnasium(ToyEnv(P, S, A), terminal="ignore")
    T = np.zeros((S, A, S))
    r = np.zeros((S, A))
    for s in range(S):
        for a in range(A):
            for p, s2, rew, _ in P[s][a]:
                T[s, a, s2] += p
                r[s, a] += p * rew
    np.testing.assert_allclose(prob.mdp().dense_transitions().numpy(), T, atol=1e-12)
    np.testing.assert_allclose(prob.reward.numpy(), r, atol=1e-12)


@pytest.mark.parametrize("space", [Box(), Discrete(0), Discrete(3, start=1), Discrete(2.0),
                                   Discrete(True), None])
@pytest.mark.parametrize("which", ["observation", "action"])
def test_from_gymnasium_refuses_non_discrete_spaces(space, which):
    P = valid_table(3, 2, 0)
    env = ToyEnv(P, space, 2) if which == "observation" else ToyEnv(P, 3, space)
    exc = refused(from_gymnasium, env)
    assert exc.field == f"env.{which}_space"


# ---------------------------------------------------------------------- seals
def seals_model(S, A, seed, **override):
    rng = np.random.default_rng(seed)
    fields = dict(transition_matrix=rng.dirichlet(np.ones(S), size=(S, A)),
                  reward_matrix=rng.normal(size=S),
                  observation_matrix=np.eye(S), feature_matrix=np.eye(S),
                  initial_state_dist=rng.dirichlet(np.ones(S)), horizon=5)
    fields.update(override)
    return SimpleNamespace(**fields)


def _nan_at(x, rng):
    x = np.array(x, dtype=float)
    x.flat[rng.integers(x.size)] = rng.choice([np.nan, np.inf, -np.inf])
    return x


SEALS_MUTATIONS = {
    "2-D transitions": lambda m, r: dict(transition_matrix=m.transition_matrix[:, 0]),
    "transitions [S, A, S+1]": lambda m, r: dict(transition_matrix=np.concatenate(
        [m.transition_matrix, np.zeros(m.transition_matrix.shape[:2] + (1,))], -1)),
    "non-finite transitions": lambda m, r: dict(transition_matrix=_nan_at(
        m.transition_matrix, r)),
    "negative transitions": lambda m, r: dict(transition_matrix=m.transition_matrix
                                              - 0.5 * (m.transition_matrix > 0)),
    "rows not summing to 1": lambda m, r: dict(transition_matrix=2 * m.transition_matrix),
    "ragged transitions": lambda m, r: dict(transition_matrix=[[[1.0]], [[0.5, 0.5]]]),
    "string transitions": lambda m, r: dict(transition_matrix="T"),
    "reward too long": lambda m, r: dict(reward_matrix=np.zeros(len(m.reward_matrix) + 1)),
    "reward too short": lambda m, r: dict(reward_matrix=np.zeros(len(m.reward_matrix) - 1)),
    "reward 4-D": lambda m, r: dict(reward_matrix=np.zeros((1, 1, 1, 1))),
    "non-finite reward": lambda m, r: dict(reward_matrix=_nan_at(m.reward_matrix, r)),
    "features wrong rows": lambda m, r: dict(feature_matrix=np.eye(len(m.reward_matrix)
                                                                   + 1)),
    "non-finite features": lambda m, r: dict(feature_matrix=_nan_at(m.feature_matrix, r)),
    "observations wrong rows": lambda m, r: dict(observation_matrix=np.ones((1, 1))
                                                 if len(m.reward_matrix) > 1 else
                                                 np.ones((2, 1))),
    "non-finite observations": lambda m, r: dict(observation_matrix=_nan_at(
        m.observation_matrix, r)),
    "real-valued observations": lambda m, r: dict(observation_matrix=0.5 + np.eye(
        len(m.reward_matrix))),
    "initial wrong length": lambda m, r: dict(initial_state_dist=np.ones(
        len(m.reward_matrix) + 1) / (len(m.reward_matrix) + 1)),
    "initial not summing to 1": lambda m, r: dict(initial_state_dist=2 * m.initial_state_dist),
    "non-finite initial": lambda m, r: dict(initial_state_dist=_nan_at(
        m.initial_state_dist, r)),
    "horizon 0": lambda m, r: dict(horizon=0),
    "fractional horizon": lambda m, r: dict(horizon=2.5),
    "string horizon": lambda m, r: dict(horizon="5"),
}


@FUZZ
@given(S=st.integers(2, 6), A=st.integers(1, 3), seed=st.integers(0, 2**16),
       mutation=st.sampled_from(sorted(SEALS_MUTATIONS)))
def test_from_seals_refuses_malformed_models(S, A, seed, mutation):
    model = seals_model(S, A, seed)
    model = seals_model(S, A, seed, **SEALS_MUTATIONS[mutation](model,
                                                                  np.random.default_rng(seed)))
    refused(from_seals, model)


@FUZZ
@given(S=st.integers(1, 6), A=st.integers(1, 3), seed=st.integers(0, 2**16),
       reward_dims=st.integers(1, 3))
def test_from_seals_reads_valid_models(S, A, seed, reward_dims):
    rng = np.random.default_rng(seed)
    R = rng.normal(size=(S, A, S)[:reward_dims])
    model = seals_model(S, A, seed, reward_matrix=R)
    prob = from_seals(model)
    T = model.transition_matrix
    want = {1: np.repeat(R[:, None], A, 1), 2: R, 3: (T * R).sum(-1) if R.ndim == 3 else R}
    np.testing.assert_allclose(prob.reward.numpy(), want[reward_dims], atol=1e-12)
    np.testing.assert_allclose(prob.mdp().dense_transitions().numpy(), T, atol=1e-12)
    assert prob.mdp().horizon == 5


# ---------------------------------------------------------------------- imitation
@dataclass
class ImTraj:
    obs: object
    acts: object
    infos: object = None
    terminal: bool = True


@dataclass
class ImTrajWithRew(ImTraj):
    rews: object = None


def fake_types():
    return SimpleNamespace(Trajectory=ImTraj, TrajectoryWithRew=ImTrajWithRew)


@pytest.fixture
def no_imitation(monkeypatch):
    """to_imitation without the imitation package: duck-typed Trajectory classes."""
    monkeypatch.setattr(interop, "_imitation_types", fake_types)


def imitation_like(T, seed):
    rng = np.random.default_rng(seed)
    return ImTraj(obs=rng.integers(0, 4, size=T + 1), acts=rng.integers(0, 3, size=T),
                  infos=[{"confidence": float(c)} for c in rng.uniform(0.1, 1.0, size=T)])


IMITATION_MUTATIONS = {
    "obs one short": lambda t: ImTraj(t.obs[:-1], t.acts, None),
    "obs one long": lambda t: ImTraj(np.append(t.obs, 0), t.acts, None),
    "no actions": lambda t: ImTraj(t.obs[:1], t.acts[:0], None),
    "fractional action": lambda t: ImTraj(t.obs, t.acts + 0.5, None),
    "negative action": lambda t: ImTraj(t.obs, t.acts - 10, None),
    "2-D actions": lambda t: ImTraj(t.obs, t.acts[:, None], None),
    "bool actions": lambda t: ImTraj(t.obs, t.acts > 0, None),
    "string actions": lambda t: ImTraj(t.obs, ["a"] * len(t.acts), None),
    "nan observation": lambda t: ImTraj(np.where(np.arange(len(t.obs)) == 0, np.nan,
                                                 t.obs), t.acts, None),
    "fractional observation": lambda t: ImTraj(t.obs + 0.25, t.acts, None),
    "negative observation": lambda t: ImTraj(t.obs - 10, t.acts, None),
    "real-valued 2-D observations": lambda t: ImTraj(np.full((len(t.obs), 2), 0.3), t.acts),
    "obs None": lambda t: ImTraj(None, t.acts),
    "infos too short": lambda t: ImTraj(t.obs, t.acts, t.infos[:-1]),
    "confidence 0": lambda t: ImTraj(t.obs, t.acts, [{"confidence": 0.0}] * len(t.acts)),
    "confidence above 1": lambda t: ImTraj(t.obs, t.acts, [{"confidence": 2.0}] *
                                           len(t.acts)),
    "confidence a string": lambda t: ImTraj(t.obs, t.acts, [{"confidence": "x"}] *
                                            len(t.acts)),
    "confidence a bool": lambda t: ImTraj(t.obs, t.acts, [{"confidence": True}] *
                                          len(t.acts)),
    "infos a dict": lambda t: ImTraj(t.obs, t.acts, {"confidence": 0.5}),
    "no obs attribute": lambda t: SimpleNamespace(acts=t.acts),
}


@FUZZ
@given(T=st.integers(1, 6), seed=st.integers(0, 2**16), where=st.integers(0, 3),
       mutation=st.sampled_from(sorted(IMITATION_MUTATIONS)))
def test_from_imitation_refuses_malformed_trajectories(T, seed, where, mutation):
    trajs = [imitation_like(T, seed + k) for k in range(4)]
    trajs[where] = IMITATION_MUTATIONS[mutation](trajs[where])
    exc = refused(from_imitation, trajs)
    assert isinstance(exc, DataValidationError)
    assert exc.field.startswith(f"trajectories[{where}]")  # names the trajectory


@pytest.mark.parametrize("bad", [None, 3, "obs", {"obs": [0]}, ImTraj([0, 1], [0])])
def test_from_imitation_refuses_what_is_not_a_list(bad):
    assert refused(from_imitation, bad).field == "trajectories"


def test_from_imitation_checks_against_the_mdp():
    mdp = TabularMDP(np.full((3, 2, 3), 1 / 3), np.ones((3, 2, 1)), np.full(3, 1 / 3), 0.9,
                     None)
    exc = refused(from_imitation, [ImTraj([0, 7, 1], [0, 1])], mdp=mdp)
    assert exc.field == "trajectories[0].states" and exc.index == 1 and exc.value == 7


def det_mdp(S, A, seed):
    rng = np.random.default_rng(seed)
    T = np.zeros((S, A, S))
    T[np.arange(S)[:, None], np.arange(A)[None], rng.integers(S, size=(S, A))] = 1.0
    return TabularMDP(T, np.ones((S, A, 1)), np.full(S, 1 / S), 0.9, None)


@FUZZ
@given(S=st.integers(1, 6), A=st.integers(1, 3), seed=st.integers(0, 2**16),
       lengths=st.lists(st.integers(1, 5), min_size=1, max_size=4))
def test_to_imitation_round_trip_keeps_every_action(no_imitation, S, A, seed, lengths):
    mdp = det_mdp(S, A, seed)
    rng = np.random.default_rng(seed)
    plain = [Trajectory(rng.integers(S, size=n), rng.integers(A, size=n)) for n in lengths]
    out = to_imitation(plain, mdp=mdp)  # final states inferred: deterministic dynamics
    assert [len(t.acts) for t in out] == lengths
    T = mdp.dense_transitions()
    assert all(T[int(t.obs[-2]), int(t.acts[-1]), int(t.obs[-1])] == 1 for t in out)
    assert from_imitation(out, observed=False) == plain
    conf = [[None if rng.random() < 0.3 else float(rng.uniform(0.01, 1)) for _ in range(n)]
            for n in lengths]
    noisy = [NoisyTrajectory(t.states, t.actions, c) for t, c in zip(plain, conf)]
    finals = rng.integers(S, size=len(lengths)).tolist()
    back = from_imitation(to_imitation(noisy, final_states=finals,
                                       reward=torch.ones(S, A)))
    assert back == noisy


TO_IMITATION_BAD = {
    "fractional final state": dict(final_states=[1.5, 0]),
    "bool final state": dict(final_states=[True, 0]),
    "negative final state": dict(final_states=[-1, 0]),
    "final state out of range": dict(final_states=[9, 0], mdp="det"),
    "too few final states": dict(final_states=[0]),
    "final states a string": dict(final_states="01"),
    "final states and drop_last": dict(final_states=[0, 0], drop_last=True),
    "no final states": dict(),
    "random successor": dict(mdp="random"),
    "reward 1-D": dict(final_states=[0, 0], reward=torch.ones(3)),
    "reward too small": dict(final_states=[0, 0], reward=torch.ones(1, 1)),
    "reward wrong shape for the mdp": dict(final_states=[0, 0], reward=torch.ones(2, 2),
                                           mdp="det"),
    "nan reward": dict(final_states=[0, 0], reward=torch.full((3, 2), math.nan)),
    "drop_last not a bool": dict(drop_last=1),
    "state outside the mdp": dict(final_states=[0, 0], mdp="small"),
}


@pytest.mark.parametrize("case", sorted(TO_IMITATION_BAD))
def test_to_imitation_refuses_bad_arguments(no_imitation, case):
    kw = dict(TO_IMITATION_BAD[case])
    mdps = {"det": det_mdp(3, 2, 0), "small": det_mdp(2, 2, 0),
            "random": TabularMDP(np.full((3, 2, 3), 1 / 3), np.ones((3, 2, 1)),
                                 np.full(3, 1 / 3), 0.9, None)}
    if "mdp" in kw:
        kw["mdp"] = mdps[kw["mdp"]]
    trajs = [Trajectory([0, 1, 2], [1, 0, 1]), Trajectory([2], [0])]
    assert isinstance(refused(to_imitation, trajs, **kw), MDPValidationError)
    assert isinstance(refused(to_imitation, None, final_states=[0]), DataValidationError)
