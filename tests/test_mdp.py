"""Tests of rimeo_ppl.mdp: validation, operators, factored builder, rollouts."""

from __future__ import annotations

import math
import pickle
import warnings

import numpy as np
import pytest
import torch

from rimeo_ppl.data import rollout
from rimeo_ppl.mdp import DTYPE, MDPValidationError, TabularMDP, factored_mdp
from rimeo_ppl.planning import occupancy, soft_policy


def _arrays(S=3, A=2, K=2):
    T = np.zeros((S, A, S))
    for s in range(S):
        T[s, 0, s] = 1.0
        T[s, 1, (s + 1) % S] = 0.5
        T[s, 1, (s + 2) % S] += 0.5
    phi = np.arange(S * A * K, dtype=float).reshape(S, A, K) / 10
    p0 = np.full(S, 1.0 / S)
    return T, phi, p0


def _raises(match, field, index=None, value=None, **kwargs):
    """Build a TabularMDP from _arrays() with overrides; check the error's fields."""
    T, phi, p0 = _arrays()
    args = {"transitions": T, "reward_features": phi, "initial": p0, "discount": 0.9,
            "horizon": 3}
    args.update(kwargs)
    with pytest.raises(MDPValidationError, match=match) as e:
        TabularMDP(**args)
    assert e.value.field == field
    assert str(e.value).startswith(field)
    if index is not None:
        assert e.value.index == index
        assert f"{field}[" in str(e.value)
    if value is not None:
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(e.value.value)
        else:
            assert e.value.value == value
    return e.value


# ---------------------------------------------------------------------- validation
def test_valid_mdp_basics():
    T, phi, p0 = _arrays()
    mdp = TabularMDP(T, phi, p0, 0.9, 3, state_names=["a", "b", "c"],
                     action_names=["stay", "go"], reward_feature_names=["x", "y"])
    assert (mdp.num_states, mdp.num_actions, mdp.num_reward_features) == (3, 2, 2)
    assert mdp.num_obs_features == 0 and mdp.obs_feature_names == []
    assert mdp.dtype == DTYPE and mdp.transitions.dtype == DTYPE
    assert mdp.allowed.dtype == torch.bool and mdp.allowed.all()
    assert mdp.state_names == ["a", "b", "c"] and mdp.action_names == ["stay", "go"]
    assert mdp.horizon == 3 and isinstance(mdp.horizon, int) and mdp.discount == 0.9
    assert "S=3" in repr(mdp) and "horizon=3" in repr(mdp)
    # default names
    m2 = TabularMDP(T, phi, p0, 1.0, np.int64(2))
    assert m2.state_names == ["s0", "s1", "s2"] and m2.reward_feature_names == ["phi0", "phi1"]
    assert m2.horizon == 2 and type(m2.horizon) is int


def test_transition_errors():
    T, phi, p0 = _arrays()
    _raises("expected 3 dimensions", "transitions", value=(3, 6), transitions=T.reshape(3, 6))
    _raises("expected shape \\[S, A, S\\]", "transitions", value=(3, 2, 4),
            transitions=np.zeros((3, 2, 4)))
    _raises("S, A > 0", "transitions", value=(0, 2, 0), transitions=np.zeros((0, 2, 0)))
    _raises("cannot convert|ragged", "transitions", transitions=[[[1.0], [1.0, 0.0]]])
    _raises("ragged or non-numeric", "transitions", value="<U1",
            transitions=np.full((3, 2, 3), "x"))
    _raises("ragged or non-numeric", "reward_features", value="object",
            reward_features=np.full((3, 2, 1), None))
    bad = T.copy()
    bad[1, 1, 2] = np.nan
    _raises("must be finite", "transitions", (1, 1, 2), float("nan"), transitions=bad)
    bad = T.copy()
    bad[2, 0, 0] = np.inf
    _raises("must be finite", "transitions", (2, 0, 0), float("inf"), transitions=bad)
    bad = T.copy()
    bad[0, 1, 1], bad[0, 1, 0] = -0.25, 0.75
    _raises("non-negative", "transitions", (0, 1, 1), -0.25, transitions=bad)
    bad = T.copy()
    bad[2, 1, 0] += 1e-5
    e = _raises("must sum to 1", "transitions", (2, 1), transitions=bad)
    assert e.value == pytest.approx(1 + 1e-5)
    # within PROB_TOL = 1e-6: accepted and renormalized (in float64 as in float32)
    ok = T.copy()
    ok[2, 1, 0] += 5e-7
    m = TabularMDP(ok, phi, p0, 0.9, 3)
    assert abs(float(m.transitions[2, 1].sum()) - 1) <= 1e-15
    assert torch.equal(m.transitions[0], torch.as_tensor(T[0]))  # exact rows kept bit for bit
    # sparse input: the same checks
    sp = torch.as_tensor(T).to_sparse()
    vals = sp.values().clone()
    vals[0] = float("nan")
    nan_sp = torch.sparse_coo_tensor(sp.indices(), vals, sp.shape, check_invariants=True)
    idx0 = tuple(int(i) for i in sp.indices()[:, 0])
    _raises("must be finite", "transitions", idx0, float("nan"), transitions=nan_sp)
    vals = sp.values().clone()
    vals[1] = -1.0
    neg_sp = torch.sparse_coo_tensor(sp.indices(), vals, sp.shape, check_invariants=True)
    _raises("non-negative", "transitions", tuple(int(i) for i in sp.indices()[:, 1]), -1.0,
            transitions=neg_sp)
    vals = sp.values().clone() * 0.5
    _raises("must sum to 1", "transitions", (0, 0),
            transitions=torch.sparse_coo_tensor(sp.indices(), vals, sp.shape,
                                                check_invariants=True))


def test_disallowed_rows_are_ignored():
    T, phi, p0 = _arrays()
    T[1, 1] = 0.0  # not a distribution, but the action is disallowed
    allowed = np.ones((3, 2), dtype=bool)
    allowed[1, 1] = False
    _raises("must sum to 1", "transitions", (1, 1), 0.0, transitions=T)
    mdp = TabularMDP(T, phi, p0, 0.9, 3, allowed=allowed)
    assert mdp.num_pairs == 5
    assert mdp.valid_pairs.tolist() == [[0, 0], [0, 1], [1, 0], [2, 0], [2, 1]]
    assert mdp.pair_index.tolist() == [[0, 1], [2, -1], [3, 4]]
    # A disallowed action with a valid row does not leak into the operators.
    T2, _, _ = _arrays()
    m2 = TabularMDP(T2, phi, p0, 0.9, 3, allowed=allowed)
    assert (m2.dense_transitions()[1, 1] == 0).all()
    assert (m2.dense_transitions()[~m2.allowed].sum() == 0)


def test_allowed_errors():
    _raises("expected shape \\(3, 2\\)", "allowed", value=(2, 3),
            allowed=np.ones((2, 3), dtype=bool))
    _raises("boolean", "allowed", allowed=np.array([[1, 2], [1, 1], [1, 1]]))
    e = _raises("at least one allowed action", "allowed", 1, [False, False],
                allowed=np.array([[1, 0], [0, 0], [1, 1]]))
    assert "allowed[1]" in str(e)
    # 0/1 integers and float tensors are accepted
    T, phi, p0 = _arrays()
    m = TabularMDP(T, phi, p0, 0.9, 3, allowed=torch.tensor([[1.0, 0.0], [1, 1], [0, 1]]))
    assert m.allowed.dtype == torch.bool and m.num_pairs == 4


def test_feature_and_initial_errors():
    T, phi, p0 = _arrays()
    _raises("expected shape \\[3, 2, K\\]", "reward_features", value=(3, 2),
            reward_features=phi[..., 0])
    _raises("expected shape \\[3, 2, K\\]", "reward_features", value=(2, 2, 2),
            reward_features=phi[:2])
    bad = phi.copy()
    bad[2, 1, 1] = -np.inf
    _raises("must be finite", "reward_features", (2, 1, 1), float("-inf"), reward_features=bad)
    _raises("expected shape \\(3,\\)", "initial", value=(2,), initial=[0.5, 0.5])
    _raises("must be finite", "initial", (1,), float("nan"), initial=[0.5, np.nan, 0.5])
    _raises("non-negative", "initial", 2, -0.5, initial=[1.0, 0.5, -0.5])
    e = _raises("must sum to 1", "initial", initial=[0.5, 0.25, 0.2])
    assert e.value == pytest.approx(0.95)


def test_discount_and_horizon_errors():
    for g in (-0.1, 1.5, float("nan"), float("inf")):
        e = _raises("must lie in \\[0, 1\\]", "discount", discount=g)
        assert e.value is g
    _raises("must be a number", "discount", value="abc", discount="abc")
    _raises("must be a number", "discount", discount=None)
    for h in (0, -2, 2.5, True, "3", 3.0):
        e = _raises("positive int or None", "horizon", horizon=h)
        assert e.value is h
    _raises("needs discount < 1", "discount", value=1.0, horizon=None, discount=1.0)
    T, phi, p0 = _arrays()
    assert TabularMDP(T, phi, p0, 0.0, None).horizon is None
    assert TabularMDP(T, phi, p0, 1.0, 1).discount == 1.0


def test_obs_features_and_names_errors():
    T, phi, p0 = _arrays()
    psi = np.zeros((3, 2, 2))
    psi[0, 1, 0] = 1
    m = TabularMDP(T, phi, p0, 0.9, 3, obs_features=psi, obs_feature_names=["u", "v"])
    assert m.num_obs_features == 2 and m.obs_feature_names == ["u", "v"]
    _raises("expected shape \\[3, 2, M\\]", "obs_features", value=(3, 2),
            obs_features=psi[..., 0])
    bad = psi.copy()
    bad[1, 0, 1] = 0.5
    _raises("binary", "obs_features", (1, 0, 1), 0.5, obs_features=bad)
    bad = psi.copy()
    bad[2, 1, 0] = np.nan
    _raises("binary", "obs_features", (2, 1, 0), float("nan"), obs_features=bad)
    _raises("expected 3 names", "state_names", value=2, state_names=["a", "b"])
    _raises("expected 2 names", "action_names", value=1, action_names=["a"])
    _raises("expected 2 names", "reward_feature_names", value=3,
            reward_feature_names=["a", "b", "c"])
    _raises("expected 2 names", "obs_feature_names", value=1, obs_features=psi,
            obs_feature_names=["u"])


def test_theta_errors():
    T, phi, p0 = _arrays()
    mdp = TabularMDP(T, phi, p0, 0.9, 3)
    for bad, shape in ((torch.zeros(3), (3,)), (torch.zeros(2, 2, 2), (2, 2, 2)),
                       (torch.tensor(1.0), ())):
        with pytest.raises(MDPValidationError, match="expected shape \\[2\\] or \\[B, 2\\]") as e:
            mdp.rewards(bad)
        assert e.value.field == "theta" and e.value.value == shape
    with pytest.raises(MDPValidationError, match="theta: must be finite"):
        mdp.check_theta([1.0, float("nan")])
    with pytest.raises(MDPValidationError, match="theta: must be finite"):
        soft_policy(mdp, torch.tensor([float("inf"), 0.0]))
    # lists, ints and float32 are converted to float64
    assert mdp.check_theta([1, 2]).dtype == DTYPE
    assert mdp.check_theta(torch.tensor([1, 2], dtype=torch.float32)).dtype == DTYPE
    torch.testing.assert_close(mdp.rewards(torch.tensor([1.0, 0.0], dtype=DTYPE)),
                               torch.as_tensor(phi[..., 0]))


def test_validation_error_pickles_and_rebuilds_from_message():
    e = MDPValidationError("transitions", "must be finite", (1, 2, 0), float("inf"))
    assert str(e) == "transitions[1, 2, 0]: must be finite (got inf)"
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is MDPValidationError and str(back) == str(e)
    assert (back.field, back.index, back.value) == ("transitions", (1, 2, 0), float("inf"))
    # what pyro.poutine.trace does to add shapes: type(e)(message)
    again = type(e)(f"{e}\nTrace Shapes: ...")
    assert isinstance(again, MDPValidationError) and str(again).startswith(str(e))
    assert again.field is None and again.index is None and again.value is None


# ---------------------------------------------------------------------- operators
@pytest.mark.parametrize("sparse", [False, True])
def test_expected_next_and_push_forward(make_mdp_arrays, sparse_coo, rng, sparse):
    arr = make_mdp_arrays(6, 3, 2, seed=3, branching=2, disallow=0.3)
    T = arr["transitions"].copy()
    # put mass on disallowed rows: it must be ignored by the operators
    T[~arr["allowed"]] = 1.0 / 6
    mdp = TabularMDP(sparse_coo(T) if sparse else T, arr["reward_features"],
                     arr["initial"], 0.9, None, allowed=arr["allowed"])
    assert mdp.is_sparse is sparse
    Tm = T * arr["allowed"][..., None]
    np.testing.assert_array_equal(mdp.dense_transitions().numpy(), Tm)
    V = torch.as_tensor(rng.normal(size=(2, 5, 6)))
    np.testing.assert_allclose(mdp.expected_next(V).numpy(),
                               np.einsum("sap,bcp->bcsa", Tm, V.numpy()), atol=1e-14, rtol=0)
    np.testing.assert_allclose(mdp.expected_next(V[0, 0]).numpy(),
                               np.einsum("sap,p->sa", Tm, V[0, 0].numpy()), atol=1e-14, rtol=0)
    m = torch.as_tensor(rng.random(size=(4, 6, 3)))
    np.testing.assert_allclose(mdp.push_forward(m).numpy(),
                               np.einsum("sap,bsa->bp", Tm, m.numpy()), atol=1e-14, rtol=0)
    np.testing.assert_allclose(mdp.push_forward(m[0]).numpy(),
                               np.einsum("sap,sa->p", Tm, m[0].numpy()), atol=1e-14, rtol=0)


def test_fingerprint(make_mdp_arrays, sparse_coo):
    arr = make_mdp_arrays(5, 3, 2, seed=4, branching=2)
    args = (arr["reward_features"], arr["initial"], 0.9, None)
    dense = TabularMDP(arr["transitions"], *args, allowed=arr["allowed"])
    sparse = TabularMDP(sparse_coo(arr["transitions"]), *args, allowed=arr["allowed"])
    fp = dense.fingerprint()
    assert len(fp) == 64 and fp == sparse.fingerprint()
    assert fp == TabularMDP(arr["transitions"], *args, allowed=arr["allowed"]).fingerprint()
    phi2 = arr["reward_features"].copy()
    phi2[0, 0, 0] += 1e-12
    changed = [
        TabularMDP(arr["transitions"], phi2, *args[1:], allowed=arr["allowed"]),
        TabularMDP(arr["transitions"], arr["reward_features"], arr["initial"], 0.8, None,
                   allowed=arr["allowed"]),
        TabularMDP(arr["transitions"], arr["reward_features"], arr["initial"], 0.9, 5,
                   allowed=arr["allowed"]),
        TabularMDP(arr["transitions"], *args,
                   allowed=arr["allowed"], obs_features=np.ones((5, 3, 1))),
    ]
    T2 = arr["transitions"].copy()
    s, a = np.argwhere(arr["allowed"])[0]
    j = np.flatnonzero(T2[s, a])[:2]
    T2[s, a, j] += [1e-10, -1e-10]
    changed.append(TabularMDP(T2, *args, allowed=arr["allowed"]))
    changed.append(TabularMDP(sparse_coo(T2), *args, allowed=arr["allowed"]))
    for m in changed:
        assert m.fingerprint() != fp


# ---------------------------------------------------------------------- factored
def _factored(**kw):
    def dynamics(s, a):
        pos, hold = s["pos"], s["hold"]
        if a == "left":
            return [(1.0, {"pos": max(pos - 1, 0), "hold": hold})]
        if a == "right":  # slips with prob 0.2; at the wall both outcomes coincide
            return [(0.8, {"pos": min(pos + 1, 2), "hold": hold}), (0.2, dict(s))]
        if a == "pick":
            return [(1.0, {"pos": pos, "hold": True})]
        return [(1.0, {"pos": pos, "hold": False})]  # drop

    def allowed(s, a):
        if a == "pick":
            return s["pos"] == 2 and not s["hold"]
        if a == "drop":
            return s["pos"] == 0 and s["hold"]
        return True

    args = dict(
        factors={"pos": [0, 1, 2, 3], "hold": [False, True]},
        actions=["left", "right", "pick", "drop"],
        dynamics=dynamics,
        reward_features=lambda s, a: [float(s["hold"]), float(a == "drop")],
        discount=0.9, horizon=4, allowed=allowed,
        obs_features=lambda s, a: [float(s["pos"] == 2)],
        valid=lambda s: not (s["pos"] == 3 and s["hold"]),
        start=[{"pos": 0, "hold": False}],
        reward_feature_names=["holding", "dropped"],
    )
    args.update(kw)
    return factored_mdp(**args)


def test_factored_mdp_structure():
    f = _factored()
    mdp = f.mdp
    # pos=3 is valid (without hold) but unreachable; (3, True) is invalid.
    assert f.factor_names == ("pos", "hold")
    assert f.states == ((0, False), (0, True), (1, False), (1, True), (2, False), (2, True))
    assert f.index == {k: i for i, k in enumerate(f.states)}
    assert mdp.num_states == 6 and mdp.num_actions == 4
    assert mdp.state_names[0] == "pos=0,hold=False" and mdp.state_names[5] == "pos=2,hold=True"
    assert mdp.action_names == ["left", "right", "pick", "drop"]
    assert mdp.reward_feature_names == ["holding", "dropped"]
    assert f.state(3) == {"pos": 1, "hold": True}
    assert f.state_index(pos=2, hold=False) == 4
    with pytest.raises(MDPValidationError, match="not a reachable state") as e:
        f.state_index(pos=3, hold=False)
    assert e.value.field == "state"
    T = mdp.dense_transitions().numpy()
    i = f.index
    assert T[i[(0, False)], 1, i[(1, False)]] == pytest.approx(0.8)
    assert T[i[(0, False)], 1, i[(0, False)]] == pytest.approx(0.2)
    assert T[i[(2, True)], 1, i[(2, True)]] == 1.0  # 0.8 + 0.2, duplicates added
    assert T[i[(1, True)], 0, i[(0, True)]] == 1.0
    assert T[i[(2, False)], 2, i[(2, True)]] == 1.0
    allowed = mdp.allowed.numpy()
    assert allowed[:, 2].tolist() == [False, False, False, False, True, False]
    assert allowed[:, 3].tolist() == [False, True, False, False, False, False]
    assert allowed[:, :2].all()
    np.testing.assert_array_equal(mdp.reward_features[i[(0, True)], 3].numpy(), [1.0, 1.0])
    np.testing.assert_array_equal(mdp.obs_features[:, 0, 0].numpy(), [0, 0, 0, 0, 1, 1])
    # initial: uniform over the reachable states by default
    np.testing.assert_allclose(mdp.initial.numpy(), np.full(6, 1 / 6))


def test_factored_mdp_initial_and_errors():
    m = _factored(initial="start").mdp
    assert m.initial.tolist() == [1.0, 0, 0, 0, 0, 0]
    m = _factored(initial=lambda s: 1.0 + s["pos"]).mdp
    np.testing.assert_allclose(m.initial.numpy(), np.array([1, 1, 2, 2, 3, 3]) / 12)
    # no start: every valid state is a root, so pos=3 (no hold) is included
    assert _factored(start=None).mdp.num_states == 7
    with pytest.raises(MDPValidationError, match="need at least one factor") as e:
        _factored(factors={})
    assert e.value.field == "factors"
    with pytest.raises(MDPValidationError, match="not a valid state") as e:
        _factored(start=[{"pos": 3, "hold": True}])
    assert e.value.field == "start" and e.value.value == {"pos": 3, "hold": True}
    with pytest.raises(MDPValidationError, match="leads to an invalid state") as e:
        _factored(valid=lambda s: not (s["pos"] == 1 and s["hold"]))
    assert e.value.field == "dynamics"
    with pytest.raises(MDPValidationError, match="'uniform', 'start' or a function") as e:
        _factored(initial="everywhere")
    assert e.value.field == "initial" and e.value.value == "everywhere"
    with pytest.raises(MDPValidationError, match="weights sum to zero"):
        _factored(initial=lambda s: 0.0)
    with pytest.raises(MDPValidationError, match="must sum to 1") as e:
        _factored(dynamics=lambda s, a: [(0.5, dict(s))])
    assert e.value.field == "transitions"


# ---------------------------------------------------------------------- rollouts
def _empirical(trajs, S, A, gamma):
    rho = np.zeros((S, A))
    sq = np.zeros((S, A))
    for tr in trajs:
        x = np.zeros((S, A))
        for t, (s, a) in enumerate(tr.pairs()):
            x[s, a] += gamma ** t
        rho += x
        sq += x ** 2
    n = len(trajs)
    return rho / n, sq / n - (rho / n) ** 2


@pytest.mark.parametrize("sparse", [False, True])
def test_rollout_seeded_and_matches_occupancy(make_mdp, make_theta, sparse):
    mdp = make_mdp(5, 3, 2, 6, 0.9, seed=17, branching=3, sparse=sparse)
    pol = soft_policy(mdp, make_theta(2, 17))
    N = 4000
    a = rollout(mdp, pol, N, 6, torch.Generator().manual_seed(1))
    b = mdp.rollout(pol, N, 6, torch.Generator().manual_seed(1))
    c = rollout(mdp, pol, N, 6, torch.Generator().manual_seed(2))
    assert a == b and a != c
    assert all(len(t) == 6 for t in a)
    assert all(bool(mdp.allowed[t.states, t.actions].all()) for t in a)
    T = mdp.dense_transitions()
    for tr in a[:200]:
        s, ac = tr.states, tr.actions
        assert (T[s[:-1], ac[:-1], s[1:]] > 0).all()
    emp, var = _empirical(a, 5, 3, 0.9)
    rho = occupancy(mdp, pol).numpy()
    # 5 sigma with the per-pair standard error of the discounted count (plus a floor).
    sigma = np.sqrt(np.maximum(var, 1e-4) / N)
    assert (np.abs(emp - rho) <= 5 * sigma).all()
    assert (emp[~mdp.allowed.numpy()] == 0).all()


@pytest.mark.parametrize("sparse", [False, True])
def test_rollout_follows_time_indexed_policy(make_mdp, sparse):
    mdp = make_mdp(5, 3, 2, 4, 0.9, seed=23, disallow=0.3, sparse=sparse)
    allowed = mdp.allowed.to(torch.int8)
    first = allowed.argmax(-1)
    last = 2 - allowed.flip(-1).argmax(-1)
    onehot = torch.nn.functional.one_hot
    pol = torch.stack([onehot(first if t % 2 == 0 else last, 3) for t in range(4)]).to(DTYPE)
    assert not torch.equal(pol[0], pol[1])
    for tr in rollout(mdp, pol, 300, 4, torch.Generator().manual_seed(5)):
        for t, (s, a) in enumerate(tr.pairs()):
            assert pol[t, s, a] == 1.0


def test_rollout_stationary_policy_and_initial(make_mdp, make_theta):
    inf = make_mdp(4, 3, 2, None, 0.8, seed=19)
    pol = soft_policy(inf, make_theta(2, 19))
    assert pol.shape == (4, 3)
    N, L = 4000, 5
    trajs = rollout(inf, pol, N, L, torch.Generator().manual_seed(3))
    # reference: the same stationary policy on a horizon-L copy of the MDP
    fin = TabularMDP(inf.transitions, inf.reward_features, inf.initial, 0.8, L,
                     allowed=inf.allowed)
    emp, var = _empirical(trajs, 4, 3, 0.8)
    rho = occupancy(fin, pol).numpy()
    assert (np.abs(emp - rho) <= 5 * np.sqrt(np.maximum(var, 1e-4) / N)).all()
    # a start-state override
    start = np.zeros(4)
    start[2] = 1.0
    trajs = rollout(inf, pol, 50, 3, torch.Generator().manual_seed(4), initial=start)
    assert all(int(t.states[0]) == 2 for t in trajs)


def test_rollout_errors(make_mdp, make_theta):
    mdp = make_mdp(4, 3, 2, 5, 0.9, seed=0)
    pol = soft_policy(mdp, make_theta(2, 0))
    for n, L, field, value in ((0, 3, "num_trajectories", 0), (3, 0, "length", 0),
                               (-1, 2, "num_trajectories", -1),
                               (2.0, 2, "num_trajectories", 2.0), (2, True, "length", True)):
        with pytest.raises(MDPValidationError, match="must be a positive int") as e:
            rollout(mdp, pol, n, L)
        assert e.value.field == field and e.value.value is value
    with pytest.raises(MDPValidationError, match="expected \\[H>=6, 4, 3\\]") as e:
        rollout(mdp, pol, 2, 6)
    assert e.value.field == "policy" and e.value.value == (5, 4, 3)
    with pytest.raises(MDPValidationError, match="expected shape \\(4, 3\\)") as e:
        rollout(mdp, pol[0, :3], 2, 2)
    assert e.value.field == "policy"
    with pytest.raises(MDPValidationError, match="expected \\[S, A\\] or \\[H, S, A\\]"):
        rollout(mdp, pol[0, 0], 2, 2)
    assert len(rollout(mdp, pol, 2, 3)) == 2  # a time-indexed policy longer than needed


# ---------------------------------------------------------------------- issue 13
def test_sparse_layouts():
    T, phi, p0 = _arrays()
    dense = TabularMDP(T, phi, p0, 0.9, 3)
    Tt = torch.as_tensor(T)
    for layout in (Tt.to_sparse_csr(), Tt.to_sparse()):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's "sparse CSR is beta"
            m = TabularMDP(layout, phi, p0, 0.9, 3)
        assert m.is_sparse and m.fingerprint() == dense.fingerprint()
    _raises("hybrid sparse", "transitions", value=(2, 3), transitions=Tt.to_sparse(2))
    import scipy.sparse

    _raises("scipy sparse", "reward_features", value="csr_matrix",
            reward_features=scipy.sparse.csr_matrix(np.eye(3)))
    m = TabularMDP(T, torch.as_tensor(phi).to_sparse(), p0, 0.9, 3)  # small arrays: dense
    assert not m.reward_features.is_sparse and m.fingerprint() == dense.fingerprint()


@pytest.mark.parametrize("allowed,substr", [
    ([[None, 1]] * 3, "non-numeric"), ([["a", "b"]] * 3, "non-numeric"),
    ([[1, 1], [1], [1, 1]], "ragged"), (np.full((3, 2), 0.5), "boolean"),
    (np.full((3, 2), np.nan), "boolean"), (torch.ones(3, 2, dtype=torch.complex64), "boolean"),
])
def test_allowed_bad_entries_are_typed_errors(allowed, substr):
    _raises(substr, "allowed", allowed=allowed)


def test_probability_tolerance_is_the_same_in_every_dtype():
    T, phi, p0 = _arrays()
    rng = np.random.default_rng(0)
    T = rng.dirichlet(np.ones(3), size=(3, 2))
    # the seals case: float32 probabilities cast to float64 (row sums off ~1e-8)
    T32 = (T + rng.normal(scale=3e-8, size=T.shape)).astype(np.float32)
    m32 = TabularMDP(T32, phi, p0, 0.9, 3)
    m64 = TabularMDP(T32.astype(np.float64), phi, p0, 0.9, 3)
    torch.testing.assert_close(m32.transitions, m64.transitions, rtol=0, atol=1e-15)
    assert (m64.transitions.sum(-1) - 1).abs().max() <= 1e-15
    # correctly rounded half precision is accepted (and renormalized)
    m16 = TabularMDP(T.astype(np.float16), phi, p0.astype(np.float16), 0.9, 3)
    assert (m16.transitions.sum(-1) - 1).abs().max() <= 1e-15
    assert abs(float(m16.initial.sum()) - 1) <= 1e-15
    bad = T.copy()
    bad[0, 0] *= 1.01
    _raises("must sum to 1", "transitions", (0, 0), transitions=bad.astype(np.float16))


def test_empty_feature_sets_and_horizon_caps():
    from rimeo_ppl.mdp import MAX_HORIZON

    T, phi, p0 = _arrays()
    _raises("K >= 1", "reward_features", value=(3, 2, 0), reward_features=np.zeros((3, 2, 0)))
    _raises("M >= 1", "obs_features", value=(3, 2, 0), obs_features=np.zeros((3, 2, 0)))
    _raises("at most", "horizon", value=10**15, horizon=10**15)
    _raises("at most", "horizon", horizon=MAX_HORIZON + 1)
    S = 100_000  # a sparse self-loop MDP whose [H, S, A] policy would not fit
    idx = torch.stack([torch.arange(S), torch.zeros(S, dtype=torch.long), torch.arange(S)])
    big = torch.sparse_coo_tensor(idx, torch.ones(S, dtype=DTYPE), (S, 1, S),
                                  check_invariants=True)
    with pytest.raises(MDPValidationError, match="2 GiB") as e:
        TabularMDP(big, np.zeros((S, 1, 1)), np.full(S, 1 / S), 0.9, 3000)
    assert e.value.field == "horizon"
    m = TabularMDP(T, phi, p0, 0.9, 3)
    with pytest.raises(MDPValidationError, match="at most"):
        m.with_horizon(10**15)


def test_strict_scalars_and_names():
    T, phi, p0 = _arrays()
    for d in (True, "0.9", [0.9], np.array([0.9]), 0.9j):
        e = _raises("must be a number", "discount", discount=d)
        assert e.value is d
    assert TabularMDP(T, phi, p0, np.float32(0.5), 3).discount == 0.5
    assert TabularMDP(T, phi, p0, torch.tensor(0.25), 3).discount == 0.25
    _raises("sequence of names", "state_names", value="abc", state_names="abc")
    _raises("sequence of names", "action_names", value="int", action_names=3)


def test_mdp_owns_its_arrays():
    T, phi, p0 = _arrays()
    Tt, phit, p0t = torch.as_tensor(T), torch.as_tensor(phi), torch.as_tensor(p0)
    m = TabularMDP(Tt, phit, p0t, 0.9, 3)
    fp = m.fingerprint()
    Tt.zero_()
    phit.fill_(float("nan"))
    p0t.fill_(-1.0)
    T[:] = 0.0  # numpy inputs too (torch.as_tensor shares their memory)
    assert m.fingerprint() == fp
    assert torch.isfinite(m.reward_features).all() and (m.initial > 0).all()
    theta = torch.tensor([1.0, -1.0], requires_grad=True)
    assert m.rewards(theta).requires_grad  # rewards stay differentiable


def test_rewards_that_overflow_are_refused():
    T, phi, p0 = _arrays()
    m = TabularMDP(T, phi * 0 + 1.0, p0, 0.9, 3)
    with pytest.raises(MDPValidationError, match="overflow"):
        m.rewards(torch.tensor([1e308, 1e308], dtype=DTYPE))


@pytest.mark.parametrize("bad,substr", [
    (lambda p: p.fill_(float("nan")), "must be finite"),
    (lambda p: p.__setitem__((0, 0, 0), -0.5), "non-negative"),
    (lambda p: p.mul_(2.0), "must sum to 1"),
])
def test_rollout_rejects_bad_policies(make_mdp, make_theta, bad, substr):
    mdp = make_mdp(4, 3, 2, 5, 0.9, seed=0)
    pol = soft_policy(mdp, make_theta(2, 0)).clone()
    bad(pol)
    with pytest.raises(MDPValidationError, match=substr) as e:
        rollout(mdp, pol, 3, 4, 0)
    assert e.value.field == "policy"


def test_rollout_rejects_disallowed_actions_and_bad_initial(make_mdp):
    mdp = make_mdp(4, 3, 2, None, 0.9, seed=1, disallow=0.4)
    assert not mdp.allowed.all()
    uniform = torch.full((4, 3), 1 / 3, dtype=DTYPE)  # ignores the allowed mask
    with pytest.raises(MDPValidationError, match="disallowed actions must have probability 0"):
        rollout(mdp, uniform, 2, 2, 0)
    ok = mdp.allowed.to(DTYPE) / mdp.allowed.sum(-1, keepdim=True)
    assert len(rollout(mdp, ok.float(), 2, 2, seed := 3)) == 2  # float32 accepted
    assert rollout(mdp, ok, 2, 2, seed)[0] == rollout(mdp, ok, 2, 2, seed)[0]
    for init in ([0.5, 0.5], [1.5, -0.5, 0, 0], [float("nan")] * 4, [0.2] * 4):
        with pytest.raises(MDPValidationError) as e:
            rollout(mdp, ok, 2, 2, 0, initial=init)
        assert e.value.field == "initial"
    with pytest.raises(MDPValidationError, match="seed"):
        rollout(mdp, ok, 2, 2, "seven")
    with pytest.raises(MDPValidationError, match="at most"):
        rollout(mdp, ok, 10**6, 10**6, 0)
    with pytest.raises(MDPValidationError, match="mdp"):
        rollout(None, ok, 2, 2)


def test_factored_mdp_bad_callbacks():
    base = dict(factors={"x": [0, 1]}, actions=["a"], discount=0.9,
                dynamics=lambda s, a: [(1.0, {"x": 1 - s["x"]})],
                reward_features=lambda s, a: [float(s["x"])])
    f = factored_mdp(**base)
    with pytest.raises(MDPValidationError, match="exactly the factors"):
        f.state_index(y=1)
    with pytest.raises(MDPValidationError, match="unhashable"):
        f.state_index(x=[1])
    with pytest.raises(MDPValidationError, match="state index"):
        f.state(5)
    for change, field in (({"dynamics": lambda s, a: None}, "dynamics"),
                          ({"dynamics": lambda s, a: [(1.0, 3)]}, "dynamics"),
                          ({"dynamics": lambda s, a: [("p", {"x": 0})]}, "dynamics"),
                          ({"reward_features": lambda s, a: [1.0] * (1 + s["x"])},
                           "reward_features"),
                          ({"reward_features": lambda s, a: "ab"}, "reward_features"),
                          ({"factors": [("x", [0, 1])]}, "factors"),
                          ({"factors": {"x": "01"}}, "factors['x']"),
                          ({"actions": []}, "actions"), ({"actions": "ab"}, "actions"),
                          ({"start": [{"y": 0}]}, "start"),
                          ({"initial": lambda s: -1.0}, "initial")):
        with pytest.raises(MDPValidationError) as e:
            factored_mdp(**{**base, **change})
        assert e.value.field == field, (change, e.value)


def test_operators_and_names_check_their_inputs():
    T, phi, p0 = _arrays()
    m = TabularMDP(T, phi, p0, 0.9, 3)
    for bad in (torch.zeros(2), torch.full((3,), float("nan")), [0.0, 0.0, 0.0]):
        with pytest.raises(MDPValidationError, match="values"):
            m.expected_next(bad)
    for bad in (torch.zeros(3), torch.full((3, 2), float("inf"))):
        with pytest.raises(MDPValidationError, match="pair_mass"):
            m.push_forward(bad)
    torch.testing.assert_close(m.expected_next(torch.ones(3, dtype=torch.float32)),
                               torch.ones(3, 2, dtype=DTYPE))
    _raises("without obs_features", "obs_feature_names", obs_feature_names=["u"])
    assert m.with_horizon(None).obs_feature_names == []
