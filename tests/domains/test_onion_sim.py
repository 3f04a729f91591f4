"""PyBullet onion-sorting simulation: physics smoke tests, primitives vs the MDP,
recorded demonstrations (validity, determinism, I/O) and the sorting evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory, load_trajectories
from rimeo_ppl.domains.onion_sorting import perception as P
from rimeo_ppl.domains.onion_sorting import primitives, sim
from rimeo_ppl.domains.onion_sorting.mdp import ACTIONS, SUCCESS, expert_policy, factored, mdp
from rimeo_ppl.mdp import MDPValidationError


@pytest.fixture(scope="module")
def scene():
    with sim.OnionScene(seed=11) as sc:
        yield sc


def _uniform_allowed():
    m = mdp()
    pol = m.allowed.to(m.dtype)
    return pol / pol.sum(-1, keepdim=True)


def test_pick_and_place_drops_onion_into_bin(scene):
    scene.setup(("conveyor", "bad", "home"))
    onion = scene.current
    start = scene.onion_position(onion)
    assert abs(start[1] - P.PICK_Y) < 1e-6 and start[2] < 0.1
    assert scene.execute("Pick", force_success=True).success
    assert scene.held is onion and scene.state() == ("home", "bad", "home")
    lifted = scene.onion_position(onion)
    assert lifted[2] > start[2] + 0.1  # carried up with the hand
    res = scene.execute("PlaceInBin", force_success=True)
    assert res.success and scene.held is None
    end = scene.onion_position(onion)
    (x0, x1), (y0, y1) = P.BIN_INNER
    # The base position ends inside the bin's AABB, resting on its floor (it fell there).
    assert x0 <= end[0] <= x1 and y0 <= end[1] <= y1, end
    assert 0.0 < end[2] < P.BIN_WALL, end
    assert end[2] == pytest.approx(sim.ONION_RADIUS + 0.006, abs=0.01)
    assert scene.state() == ("bin", "unknown", "bin")


def test_place_on_conveyor_and_claim_move_onions_along_the_belt(scene):
    for a in scene.setup(("eye", "good", "eye")):
        scene.execute(a, force_success=True)
    onion = scene.current
    assert scene.execute("PlaceOnConveyor", force_success=True).success
    placed = scene.onion_position(onion)
    assert placed[1] == pytest.approx(P.PLACE_Y, abs=0.01)
    assert placed[2] == pytest.approx(sim.ONION_Z, abs=0.01)
    assert scene.state() == ("placed", "unknown", "conveyor")
    before = {o.body: scene.onion_position(o) for o in scene.belt_onions()}
    assert scene.execute("ClaimNewOnion", force_success=True).success
    for o in scene.belt_onions():
        if o.body in before:
            np.testing.assert_allclose(scene.onion_position(o) - before[o.body],
                                       [0.0, sim.QUEUE_SPACING, 0.0], atol=1e-6)
    assert scene.current is not onion
    assert scene.state() == ("conveyor", "unknown", "conveyor")  # the hand stays


def test_grasp_tolerance_gives_the_mdp_success_probability(scene):
    # Analytic: P(|e| < tol) for a 2-D isotropic Gaussian hand error.
    p = 1 - math.exp(-sim.GRASP_TOLERANCE ** 2 / (2 * sim.GRASP_SIGMA ** 2))
    assert p == pytest.approx(SUCCESS, abs=1e-12)
    # Empirical: the physical grasp check (100 picks) agrees within binomial noise.
    ok = 0
    n = 100
    scene.rendering = False  # physics and kinematics only
    try:
        for _ in range(n):
            scene.setup(("conveyor", "unknown", "home"))
            res = scene.execute("Pick")
            ok += res.success
            if res.success:
                assert scene.state()[0] == "home"
            else:  # a slipped grasp leaves the state unchanged, hand back home
                assert scene.state() == ("conveyor", "unknown", "home")
    finally:
        scene.rendering = True
    sd = math.sqrt(SUCCESS * (1 - SUCCESS) / n)
    assert abs(ok / n - SUCCESS) < 4 * sd + 1 / n, ok


def test_failed_primitives_leave_the_state_unchanged(scene, monkeypatch):
    monkeypatch.setattr(primitives, "_fails", lambda scene, force_success: not force_success)
    for state, action in [(("home", "unknown", "home"), "Inspect"),
                          (("eye", "bad", "eye"), "PlaceInBin"),
                          (("eye", "good", "eye"), "PlaceOnConveyor"),
                          (("bin", "unknown", "bin"), "ClaimNewOnion")]:
        for a in scene.setup(state):
            scene.execute(a, force_success=True)
        assert scene.state() == state
        res = scene.execute(action)
        assert not res.success
        assert scene.state() == state, action
    monkeypatch.setattr(primitives, "GRASP_SIGMA", 1.0)  # the hand always misses
    scene.setup(("conveyor", "unknown", "bin"))
    assert not scene.execute("Pick").success
    assert scene.state() == ("conveyor", "unknown", "bin")


def test_every_start_state_is_reachable_and_impossible_actions_raise(scene):
    fm = factored()
    for st in fm.states:
        for a in scene.setup(st):
            scene.execute(a, force_success=True)
        assert scene.state() == st
    scene.setup(("conveyor", "unknown", "home"))
    with pytest.raises(RuntimeError, match="not possible"):
        scene.execute("PlaceInBin")
    assert not scene.execute("PlaceInBin", evaluation=True).success  # a no-op
    with pytest.raises(ValueError, match="unknown action"):
        scene.execute("Jump")


def test_record_demonstrations_valid_deterministic_and_saved(tmp_path):
    m = mdp()
    noisy, truth = sim.record_demonstrations(4, 3, seed=4, policy=_uniform_allowed(),
                                             save_to=tmp_path)
    assert len(noisy) == len(truth) == 4
    T = m.dense_transitions()
    for nt, tr in zip(noisy, truth):
        assert isinstance(nt, NoisyTrajectory) and isinstance(tr, Trajectory)
        assert len(nt) == len(tr) == 3
        assert m.allowed[nt.states, nt.actions].all()  # observed pairs are valid pairs
        assert m.allowed[tr.states, tr.actions].all()
        assert ((nt.confidence > 0) & (nt.confidence <= 1)).all()
        for t in range(2):  # the ground truth follows the MDP's dynamics
            assert T[tr.states[t], tr.actions[t], tr.states[t + 1]] > 0
    noisy2, truth2 = sim.record_demonstrations(4, 3, seed=4, policy=_uniform_allowed())
    assert noisy == noisy2 and truth == truth2
    assert load_trajectories(tmp_path / "noisy.jsonl") == noisy
    assert load_trajectories(tmp_path / "truth.jsonl") == truth
    noisy3, _ = sim.record_demonstrations(4, 3, seed=5, policy=_uniform_allowed())
    assert noisy3 != noisy


def test_record_demonstrations_expert_policy_matches_the_truth_mostly():
    noisy, truth = sim.record_demonstrations(6, 3, seed=0)
    pol = expert_policy()
    agree = 0
    for nt, tr in zip(noisy, truth):
        assert (pol[tr.states, tr.actions] == 1).all()  # the demonstrator is the expert
        agree += int(((nt.states == tr.states) & (nt.actions == tr.actions)).sum())
    assert 0.5 < agree / 18 <= 1.0


def test_noisier_camera_can_be_requested():
    quiet, truth = sim.record_demonstrations(3, 3, seed=2, pixel_noise=0.0, depth_noise=0.0,
                                             rgb_noise=0.0)
    noisy, truth2 = sim.record_demonstrations(3, 3, seed=2, depth_noise=0.3)
    assert truth == truth2  # the demonstration does not depend on the camera
    assert sum(float(n.confidence.mean()) for n in noisy) < sum(
        float(q.confidence.mean()) for q in quiet)


def test_demonstration_policy_is_validated():
    m = mdp()
    bad = torch.zeros(m.num_states, m.num_actions, dtype=m.dtype)
    bad[:, 0] = 1.0  # ClaimNewOnion everywhere: disallowed in most states
    with pytest.raises(MDPValidationError, match="policy"):
        sim.record_demonstrations(1, 2, policy=bad)
    with pytest.raises(MDPValidationError, match="policy"):
        sim.record_demonstrations(1, 2, policy=torch.ones(3, 3))


def test_evaluate_sorting_expert_policy_sorts_well():
    res = sim.evaluate_sorting(expert_policy(), collections=2, seed=1)
    print("expert sorting (2 collections):", res.to_dict())
    assert res.tp + res.fp + res.tn + res.fn == 8
    assert res.tp + res.fn == 4 and res.fp + res.tn == 4
    assert res.precision >= 0.75 and res.recall >= 0.5
    assert res.capped == 0


def test_evaluate_sorting_caps_a_policy_that_never_finishes():
    m = mdp()
    pol = torch.zeros(m.num_states, m.num_actions, dtype=m.dtype)
    pol[:, ACTIONS.index("Inspect")] = 1.0  # never picks: nothing can happen
    res = sim.evaluate_sorting(pol, collections=1, onions_per_collection=3, blemished=1,
                               max_steps_per_onion=2)
    assert res.capped == 3 and res.steps == 6
    assert (res.tp, res.fp, res.tn, res.fn) == (0, 0, 2, 1)
    assert res.precision == 0.0 and res.recall == 0.0
    again = sim.evaluate_sorting(pol, collections=1, onions_per_collection=3, blemished=1,
                                 max_steps_per_onion=2)
    assert again == res  # deterministic under the seed


@pytest.mark.slow
def test_evaluate_sorting_paper_setting():
    res = sim.evaluate_sorting(expert_policy(), collections=6, seed=0)
    print("expert sorting (6 x 4 onions):", res.to_dict())
    assert res.tp + res.fn == 12 and res.fp + res.tn == 12
    assert res.precision >= 0.8 and res.recall >= 0.6
