"""Tests for domains/perimeter_patrol/mdp.py: the tabular perimeter-patrol domain."""

import numpy as np
import pytest
import torch
from eq6_reference import brute_obs_matrix

from rimeo_ppl import MDPValidationError, NoisyTrajectory, Trajectory
from rimeo_ppl.domains import perimeter_patrol as D
from rimeo_ppl.models.observation import pair_obs_features

EAST, NORTH, WEST, SOUTH = range(4)


def idx(row, col, heading):
    return D.factored().state_index(row=row, col=col, heading=heading)


def act(name):
    return D.ACTIONS.index(name)


def test_map_geometry():
    assert len(D.GRID) == 17 and all(len(r) == 9 for r in D.GRID)
    expected = ({(0, c) for c in range(1, 9)} | {(16, c) for c in range(1, 9)}
                | {(r, 1) for r in range(1, 16)})
    assert set(D.OPEN_CELLS) == expected and len(D.OPEN_CELLS) == 31
    assert [D.cell_position(i) for i in range(31)] == list(D.OPEN_CELLS)
    assert D.is_open(0, 8) and D.is_open(8, 1) and not D.is_open(8, 2)
    assert not D.is_open(-1, 1) and not D.is_open(0, 0) and not D.is_open(17, 1)


def test_counts_and_names():
    m = D.mdp()
    assert (m.num_states, m.num_actions, m.num_pairs) == (124, 4, 496)
    assert m.num_reward_features == 6 and m.num_obs_features == len(D.OBS_FEATURES) == 16
    assert m.discount == 0.99 and m.horizon is None
    assert m.allowed.all()
    torch.testing.assert_close(m.initial, torch.full((124,), 1 / 124, dtype=torch.float64))
    assert m.action_names == list(D.ACTIONS)
    assert list(D.OBS_FEATURES[:4]) == ["MoveForward", "TurnRight", "InHallwayColumn",
                                        "InTopRow"]
    poses = {D.state_pose(s) for s in range(124)}
    assert poses == {(r, c, h) for (r, c) in D.OPEN_CELLS for h in range(4)}
    assert D.mdp() is m


def test_transitions():
    m = D.mdp()
    T = m.dense_transitions()
    assert (T >= 0).all()
    torch.testing.assert_close(T.sum(-1), torch.ones(124, 4, dtype=torch.float64))
    s = idx(8, 1, NORTH)
    assert T[s, act("MoveForward"), idx(7, 1, NORTH)] == pytest.approx(0.95)
    assert T[s, act("MoveForward"), s] == pytest.approx(0.05)
    assert T[s, act("TurnLeft"), idx(8, 1, WEST)] == pytest.approx(0.95)
    assert T[s, act("TurnRight"), idx(8, 1, EAST)] == pytest.approx(0.95)
    assert T[s, act("Stop"), s] == 1.0
    for wall in (idx(8, 1, EAST), idx(0, 8, EAST), idx(0, 5, NORTH), idx(16, 1, SOUTH)):
        assert T[wall, act("MoveForward"), wall] == 1.0
    assert T[idx(16, 3, WEST), act("MoveForward"), idx(16, 2, WEST)] == pytest.approx(0.95)


def test_reward_features():
    phi = D.mdp().reward_features
    assert ((phi == 0) | (phi == 1)).all()
    f = lambda s, a: {D.REWARD_FEATURES[k] for k in phi[s, act(a)].nonzero().squeeze(1).tolist()}  # noqa: E731,E501
    assert f(idx(8, 1, NORTH), "MoveForward") == {"Moved"}
    assert f(idx(8, 1, EAST), "MoveForward") == set()
    assert f(idx(8, 1, EAST), "Stop") == set()
    assert f(idx(8, 1, EAST), "TurnLeft") == {"TurnInLongHallway"}
    assert f(idx(1, 1, NORTH), "TurnRight") == {"TurnInLongHallway", "TurnAtCorner"}
    assert f(idx(0, 1, NORTH), "TurnRight") == {"TurnAtCorner"}
    assert f(idx(16, 2, EAST), "TurnLeft") == {"TurnAtCorner", "TurnInCols2to3"}
    assert f(idx(0, 5, EAST), "TurnLeft") == {"TurnInCols4to5"}
    assert f(idx(16, 7, WEST), "TurnRight") == {"TurnInCols6to8"}
    torch.testing.assert_close(D.true_theta(), torch.tensor([1, 0, 0, 0, 0.75, 0],
                                                            dtype=torch.float64))


def test_observation_features():
    m = D.mdp()
    psi = pair_obs_features(m)
    assert ((psi == 0) | (psi == 1)).all()
    assert torch.unique(psi, dim=0).shape[0] == m.num_pairs
    col = D.OBS_FEATURES.index
    s = idx(0, 1, EAST)
    v = m.obs_features[s, act("TurnRight")]
    assert v[col("TurnRight")] == 1 and v[col("MoveForward")] == 0
    assert v[col("InHallwayColumn")] == 1 and v[col("InTopRow")] == 1
    assert m.obs_features[idx(16, 4, EAST), act("Stop"), :4].tolist() == [0, 0, 0, 0]

    def differing(a1, a2):
        d = m.obs_features[s, act(a1)] != m.obs_features[s, act(a2)]
        return {D.OBS_FEATURES[j] for j in d.nonzero().squeeze(1).tolist()}

    # The noisy features' confusions: moving vs standing still, left vs right turn.
    assert differing("MoveForward", "Stop") == {"MoveForward"}
    assert differing("TurnLeft", "TurnRight") == {"TurnRight"}


def test_expert_patrols_the_hallway():
    m = D.mdp()
    pi = D.expert_policy()
    assert ((pi == 0) | (pi == 1)).all() and (pi.sum(-1) == 1).all()
    start = torch.zeros(124, dtype=torch.float64)
    start[idx(8, 1, NORTH)] = 1
    traj = m.rollout(pi, 1, 300, torch.Generator().manual_seed(0), initial=start)[0]
    poses = [D.state_pose(int(s)) for s in traj.states]
    cells = [(r, c) for r, c, _ in poses]
    actions = [D.ACTIONS[int(a)] for a in traj.actions]
    assert "Stop" not in actions
    # Both ends of the patrol are visited, and the whole long hallway between them.
    assert (0, 5) in cells and (16, 5) in cells
    assert {(r, 1) for r in range(17)} <= set(cells)
    # It keeps cycling: it goes from one end to the other repeatedly.
    ends = [0 if c == (0, 5) else 16 for c in cells if c in ((0, 5), (16, 5))]
    switches = sum(1 for a, b in zip(ends, ends[1:]) if a != b)
    assert switches >= 4
    # It turns around in the rewarded region (columns 4-5) and not elsewhere in the rows.
    turns = [(r, c) for (r, c, _), a in zip(poses, actions) if a.startswith("Turn")]
    assert all(c == 1 or 4 <= c <= 5 for r, c in turns)


def test_true_reliability():
    p = D.true_reliability()
    expected = torch.ones(16, dtype=torch.float64)
    expected[:2] = 0.7
    torch.testing.assert_close(p, expected)
    q = D.true_reliability({"InTopRow": 0.2, "MoveForward": 0.1})
    assert q[3] == pytest.approx(0.8) and q[0] == pytest.approx(0.9) and q[1] == 1.0
    with pytest.raises(MDPValidationError):
        D.true_reliability({"TurnLeft": 0.3})


def test_simulate_shapes_determinism_and_noise_free_case():
    noisy, truth = D.simulate(6, 5, seed=torch.Generator().manual_seed(3))
    assert len(noisy) == len(truth) == 6
    assert all(isinstance(t, NoisyTrajectory) and len(t) == 5 for t in noisy)
    assert all(type(t) is Trajectory and len(t) == 5 for t in truth)
    assert D.simulate(6, 5, seed=torch.Generator().manual_seed(3)) == (noisy, truth)
    assert D.simulate(6, 5, seed=torch.Generator().manual_seed(4)) != (noisy, truth)
    clean, truth0 = D.simulate(20, 8, noise=0.0, seed=torch.Generator().manual_seed(1))
    for o, g in zip(clean, truth0):
        assert torch.equal(o.states, g.states) and torch.equal(o.actions, g.actions)
        assert (o.confidence == 1).all()


def test_simulate_flip_frequencies_and_confidences_match_the_noise_model():
    m = D.mdp()
    noisy, truth = D.simulate(200, 20, noise=0.3, seed=torch.Generator().manual_seed(5))
    p = D.true_reliability(0.3)
    psi = pair_obs_features(m)
    g = torch.cat([m.pair_index[t.states, t.actions] for t in truth])
    o = torch.cat([m.pair_index[t.states, t.actions] for t in noisy])
    c = torch.cat([t.confidence for t in noisy])
    assert ((c > 0) & (c <= 1)).all()
    torch.testing.assert_close(c, torch.as_tensor(brute_obs_matrix(m, p, False))[g, o])
    P = torch.as_tensor(brute_obs_matrix(m, p))
    for j, name in enumerate(D.OBS_FEATURES):
        flipped = psi[o, j] != psi[g, j]
        q = (P[g] * (psi[None, :, j] != psi[g, j][:, None])).sum(-1)
        tol = 5 * float((q * (1 - q)).sum().sqrt()) + 1e-9
        assert abs(float(flipped.sum()) - float(q.sum())) <= tol, name
        if name in D.NOISY_FEATURES:
            # Each noisy feature flips with exactly its noise on the patrol's pairs.
            torch.testing.assert_close(q[(q > 0)], torch.full_like(q[q > 0], 0.3))
        else:
            assert not flipped.any(), name


def test_patrol_figure_on_the_hallway(tmp_path):
    import rimeo_ppl.domains.perimeter_patrol as patrol
    from rimeo_ppl.domains.perimeter_patrol.plots import plot_patrol

    m = patrol.mdp()
    expert = patrol.expert_policy().numpy()
    arrays = {"true_theta": patrol.true_theta().numpy(), "expert_policy": expert,
              "rimeo.theta": np.tile(patrol.true_theta().numpy(), (2, 3, 1)),
              "rimeo.policy": np.stack([expert, expert])}
    path = plot_patrol(arrays, tmp_path, "patrol-sim")
    assert patrol.figures(arrays, tmp_path, "patrol-sim") == [path]  # the domain's hook
    assert path.name == "patrol.png" and path.stat().st_size > 10_000
    assert m.num_states == 124
