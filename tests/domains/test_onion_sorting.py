"""Tests for domains/onion_sorting/mdp.py: the tabular onion-sorting domain."""

import pytest
import torch
from eq6_reference import brute_obs_matrix

from rimeo_ppl import MDPValidationError, NoisyTrajectory, Trajectory
from rimeo_ppl.domains import onion_sorting as D
from rimeo_ppl.models.observation import pair_obs_features

# The 19 states derived by hand: every (onion, prediction, ee) reachable from an onion on
# the conveyor (any prediction, hand anywhere) under the allowed actions.
EXPECTED_STATES = (
    {("conveyor", p, e) for p in ("bad", "good", "unknown")
     for e in ("conveyor", "eye", "bin", "home")}
    | {("home", p, "home") for p in ("bad", "good", "unknown")}
    | {("eye", "bad", "eye"), ("eye", "good", "eye"), ("bin", "unknown", "bin"),
       ("placed", "unknown", "conveyor")}
)


def idx(onion, prediction, ee):
    return D.factored().state_index(onion=onion, prediction=prediction, ee=ee)


def act(name):
    return D.ACTIONS.index(name)


def test_counts_and_names():
    m = D.mdp()
    assert set(D.factored().states) == EXPECTED_STATES
    assert (m.num_states, m.num_actions, m.num_pairs) == (19, 5, 29)
    assert m.num_reward_features == 11 and m.num_obs_features == 11
    assert m.discount == 0.99 and m.horizon is None
    torch.testing.assert_close(m.initial, torch.full((19,), 1 / 19, dtype=torch.float64))
    assert m.action_names == list(D.ACTIONS)
    assert m.reward_feature_names == list(D.REWARD_FEATURES)
    assert m.obs_feature_names == list(D.OBS_FEATURES)
    assert list(D.OBS_FEATURES[:8]) == list(D.PAPER_OBS_FEATURES)
    assert len(set(m.state_names)) == 19
    assert D.mdp() is m  # cached


def test_transitions_are_valid_and_follow_the_reference_dynamics():
    m = D.mdp()
    T = m.dense_transitions()
    assert (T >= 0).all()
    sums = T.sum(-1)
    torch.testing.assert_close(sums[m.allowed], torch.ones(m.num_pairs, dtype=torch.float64))
    assert (sums[~m.allowed] == 0).all()
    # Inspect an unknown onion in hand: bad or good with 1/2 each, times success 0.95.
    row = T[idx("home", "unknown", "home"), act("Inspect")]
    assert row[idx("eye", "bad", "eye")] == pytest.approx(0.475)
    assert row[idx("eye", "good", "eye")] == pytest.approx(0.475)
    assert row[idx("home", "unknown", "home")] == pytest.approx(0.05)
    row = T[idx("eye", "good", "eye"), act("PlaceOnConveyor")]
    assert row[idx("placed", "unknown", "conveyor")] == pytest.approx(0.95)
    row = T[idx("bin", "unknown", "bin"), act("ClaimNewOnion")]
    assert row[idx("conveyor", "unknown", "bin")] == pytest.approx(0.95)
    # Claiming again with an unknown onion on the conveyor changes nothing.
    s = idx("conveyor", "unknown", "eye")
    assert T[s, act("ClaimNewOnion"), s] == pytest.approx(1.0)
    # Allowed actions depend on the state.
    allowed = lambda s: {D.ACTIONS[a] for a in m.allowed[s].nonzero().squeeze(1).tolist()}  # noqa: E731
    assert allowed(idx("home", "bad", "home")) == {"PlaceInBin"}
    assert allowed(idx("home", "good", "home")) == {"PlaceOnConveyor"}
    assert allowed(idx("home", "unknown", "home")) == {"Inspect"}
    assert allowed(idx("conveyor", "bad", "bin")) == {"Pick"}
    assert allowed(idx("conveyor", "good", "bin")) == {"Pick", "ClaimNewOnion"}
    assert allowed(idx("eye", "bad", "eye")) == {"PlaceInBin", "PlaceOnConveyor"}


def test_reward_features_spot_checks():
    m = D.mdp()
    phi = m.reward_features
    assert ((phi == 0) | (phi == 1)).all()
    f = lambda s, a: {D.REWARD_FEATURES[k] for k in phi[s, act(a)].nonzero().squeeze(1).tolist()}  # noqa: E731,E501
    assert f(idx("eye", "bad", "eye"), "PlaceInBin") == {
        "BadNotPlacedOnConveyor", "BadPlacedInBin", "NotStayingStill"}
    assert f(idx("eye", "bad", "eye"), "PlaceOnConveyor") == {"NotStayingStill"}
    assert f(idx("eye", "good", "eye"), "PlaceOnConveyor") == {
        "GoodPlacedOnConveyor", "GoodNotPlacedInBin", "NotStayingStill"}
    assert f(idx("conveyor", "unknown", "bin"), "Pick") == {"PickUnknownOnion",
                                                            "NotStayingStill"}
    assert f(idx("conveyor", "unknown", "bin"), "ClaimNewOnion") == {"ClaimNewOnion"}
    assert f(idx("home", "unknown", "home"), "Inspect") == {"InspectPickedOnion",
                                                            "NotStayingStill"}
    assert f(idx("conveyor", "bad", "home"), "Pick") == {
        "BadNotPlacedOnConveyor", "PickKnownBadOnion", "NotStayingStill"}
    assert f(idx("conveyor", "good", "eye"), "ClaimNewOnion") == {
        "GoodNotPlacedInBin", "NotStayingStill", "ClaimNewOnion"}
    assert f(idx("home", "good", "home"), "PlaceOnConveyor") == {
        "GoodPlacedOnConveyor", "GoodNotPlacedInBin", "NotStayingStill"}
    assert f(idx("placed", "unknown", "conveyor"), "ClaimNewOnion") == {"ClaimNewOnion",
                                                                        "NotStayingStill"}
    # The list-variant features are identically zero.
    assert (phi[..., D.REWARD_FEATURES.index("CreateList")] == 0).all()
    assert (phi[..., D.REWARD_FEATURES.index("FinishList")] == 0).all()
    torch.testing.assert_close(D.true_theta(), torch.tensor(
        [.13986, .13986, .13986, .13986, .013986, .006993, 0, .27972, 0, 0, .27972],
        dtype=torch.float64))


def test_observation_features_identify_pairs_and_express_fig1b_confusions():
    m = D.mdp()
    psi = pair_obs_features(m)
    assert ((psi == 0) | (psi == 1)).all()
    assert torch.unique(psi, dim=0).shape[0] == m.num_pairs

    def differing(p1, p2):
        v1 = m.obs_features[p1[0], act(p1[1])]
        v2 = m.obs_features[p2[0], act(p2[1])]
        return {D.OBS_FEATURES[j] for j in (v1 != v2).nonzero().squeeze(1).tolist()}

    # Fig. 1b top: a blemished onion seen as unblemished while going to the bin.
    assert differing((idx("eye", "bad", "eye"), "PlaceInBin"),
                     (idx("eye", "good", "eye"), "PlaceInBin")) == {"BlemishedOnion"}
    # Fig. 1b bottom: an onion held in the hover region seen in the eye region.
    assert differing((idx("home", "bad", "home"), "PlaceInBin"),
                     (idx("eye", "bad", "eye"), "PlaceInBin")) == {"HandAtEye"}
    # The code's noise: PlaceInBin and PlaceOnConveyor swapped for a bad onion.
    assert differing((idx("eye", "bad", "eye"), "PlaceInBin"),
                     (idx("eye", "bad", "eye"), "PlaceOnConveyor")) == {"OnionToBin",
                                                                         "OnionToTable"}


def test_expert_policy_sorts_onions():
    m = D.mdp()
    pi = D.expert_policy()
    assert pi.shape == (19, 5)
    assert ((pi == 0) | (pi == 1)).all() and (pi.sum(-1) == 1).all()
    assert (pi[~m.allowed] == 0).all()
    best = lambda s: D.ACTIONS[int(pi[s].argmax())]  # noqa: E731
    assert best(idx("home", "unknown", "home")) == "Inspect"
    assert best(idx("eye", "bad", "eye")) == "PlaceInBin"
    assert best(idx("eye", "good", "eye")) == "PlaceOnConveyor"
    for e in ("conveyor", "eye", "bin", "home"):
        assert best(idx("conveyor", "unknown", e)) == "Pick"
    assert best(idx("bin", "unknown", "bin")) == "ClaimNewOnion"
    assert best(idx("placed", "unknown", "conveyor")) == "ClaimNewOnion"
    # Roll out from a fresh onion: pick -> inspect -> bin/conveyor by quality -> claim.
    start = torch.zeros(19, dtype=torch.float64)
    start[idx("conveyor", "unknown", "conveyor")] = 1
    traj = m.rollout(pi, 1, 200, torch.Generator().manual_seed(0), initial=start)[0]
    steps = [(D.factored().states[s], D.ACTIONS[a]) for s, a in traj.pairs()]
    # Collapse the 5% failures (the same pair repeated).
    steps = [x for i, x in enumerate(steps) if i == 0 or x != steps[i - 1]]
    cycle = ["Pick", "Inspect", "Place", "ClaimNewOnion"]
    for i, (state, a) in enumerate(steps):
        assert a.startswith(cycle[i % 4]), (i, state, a)
        if a.startswith("Place"):
            assert a == {"bad": "PlaceInBin", "good": "PlaceOnConveyor"}[state[1]]
    places = {a for _, a in steps if a.startswith("Place")}
    assert places == {"PlaceInBin", "PlaceOnConveyor"}


def test_true_reliability():
    p = D.true_reliability()
    expected = torch.ones(11, dtype=torch.float64)
    for name in ("BlemishedOnion", "OnionToBin", "OnionToTable"):
        expected[D.OBS_FEATURES.index(name)] = 0.7
    torch.testing.assert_close(p, expected)
    torch.testing.assert_close(D.true_reliability(0), torch.ones(11, dtype=torch.float64))
    q = D.true_reliability({"HandAtEye": 0.1})
    assert q[D.OBS_FEATURES.index("HandAtEye")] == pytest.approx(0.9)
    assert q.sum() == pytest.approx(10.9)
    with pytest.raises(MDPValidationError):
        D.true_reliability({"NoSuchFeature": 0.1})


def test_simulate_shapes_determinism_and_noise_free_case():
    m = D.mdp()
    noisy, truth = D.simulate(5, 4, seed=torch.Generator().manual_seed(7))
    assert len(noisy) == len(truth) == 5
    assert all(isinstance(t, NoisyTrajectory) and len(t) == 4 for t in noisy)
    assert all(type(t) is Trajectory and len(t) == 4 for t in truth)
    assert all(m.allowed[t.states, t.actions].all() for t in noisy + truth)
    again = D.simulate(5, 4, seed=torch.Generator().manual_seed(7))
    assert again == (noisy, truth)
    clean, truth0 = D.simulate(20, 6, noise=0.0, seed=torch.Generator().manual_seed(1))
    for o, g in zip(clean, truth0):
        assert torch.equal(o.states, g.states) and torch.equal(o.actions, g.actions)
        assert (o.confidence == 1).all()
    # A custom policy is used for the ground truth.
    uniform = m.allowed.double() / m.allowed.sum(-1, keepdim=True)
    _, tr = D.simulate(50, 5, noise=0.0, policy=uniform,
                       seed=torch.Generator().manual_seed(2))
    assert any(D.ACTIONS[int(a)] == "ClaimNewOnion"
               and D.factored().states[int(s)][0] == "conveyor"
               for t in tr for s, a in zip(t.states, t.actions))


def test_simulate_flip_frequencies_and_confidences_match_the_noise_model():
    m = D.mdp()
    noise = {"BlemishedOnion": 0.3, "OnionToBin": 0.3, "OnionToTable": 0.3}
    noisy, truth = D.simulate(400, 20, noise=noise, seed=torch.Generator().manual_seed(11))
    p = D.true_reliability(noise)
    psi = pair_obs_features(m)
    g = torch.cat([m.pair_index[t.states, t.actions] for t in truth])
    o = torch.cat([m.pair_index[t.states, t.actions] for t in noisy])
    c = torch.cat([t.confidence for t in noisy])
    assert ((c > 0) & (c <= 1)).all()
    torch.testing.assert_close(c, torch.as_tensor(brute_obs_matrix(m, p, False))[g, o])
    P = torch.as_tensor(brute_obs_matrix(m, p))
    for j, name in enumerate(D.OBS_FEATURES):
        flipped = psi[o, j] != psi[g, j]
        q = (P[g] * (psi[None, :, j] != psi[g, j][:, None])).sum(-1)  # per-step P(flip)
        tol = 5 * float((q * (1 - q)).sum().sqrt()) + 1e-9
        assert abs(float(flipped.sum()) - float(q.sum())) <= tol, name
        if name not in noise:
            assert not flipped.any(), name
        else:
            assert flipped.any(), name
